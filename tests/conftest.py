import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["HF_HUB_OFFLINE"] = "1"  # no default test downloads (a hub id must fail at once)
os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")  # transformers' "Loading weights" bars

import importlib.util  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

_NETGUARD_DIR = Path(__file__).parent / "netguard"
_spec = importlib.util.spec_from_file_location("robot_dift_test_netguard", _NETGUARD_DIR / "sitecustomize.py")
netguard = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(netguard)

# The fast tier (`bash scripts/test.sh --fast`, or `pytest --fast`): the default run less the tests
# marked `heavy`. Heavy = an end-to-end path (build, train, export, evaluate, serve a tiny policy, a
# real subprocess) that costs seconds to tens of seconds, whose parts the fast tier checks one by
# one. Tests can carry @pytest.mark.heavy themselves; these node-id prefixes (chosen from
# `--durations`, see docs/measured/test_suite.md) mark the rest. A whole module listed here is not
# even imported by --fast.
HEAVY = ()


def pytest_addoption(parser):
    parser.addoption(
        "--fast",
        action="store_true",
        help="the inner-loop tier: the default run without the tests marked heavy (tests/conftest.py)",
    )


def pytest_configure(config):
    # tiny ops: one thread is as fast, and far faster when other processes load the 2 cores
    torch.set_num_threads(1)
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    # tiny random component folders are written once per session (per xdist worker: no two
    # processes write one folder), away from the user's cache
    owner = os.environ.get("_ROBOT_DIFT_TEST_CACHE_OWNER")  # set when this file made the folder
    if "ROBOT_DIFT_CACHE" not in os.environ or owner not in (None, worker or "main"):
        os.environ["ROBOT_DIFT_CACHE"] = tempfile.mkdtemp(prefix="robot_dift_test_cache_")
        os.environ["_ROBOT_DIFT_TEST_CACHE_OWNER"] = worker or "main"
    # no default test reaches the network: this process and its Python subprocesses
    record = Path(tempfile.mkdtemp(prefix="robot_dift_netguard_")) / "connects.txt"
    record.touch()
    config._netguard_record = record
    netguard.install(str(record))
    os.environ[netguard.ENV] = str(record)
    os.environ["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(_NETGUARD_DIR), os.environ.get("PYTHONPATH")) if p
    )


def _is_heavy(nodeid: str) -> bool:
    return any(nodeid == h or nodeid.startswith(h + "::") or nodeid.startswith(h + "[") for h in HEAVY)


def pytest_ignore_collect(collection_path, config):
    if config.getoption("--fast") and collection_path.suffix == ".py":
        rel = collection_path.relative_to(config.rootpath).as_posix()
        return rel in HEAVY or None
    return None


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _is_heavy(item.nodeid):
            item.add_marker(pytest.mark.heavy)
    if config.getoption("--fast"):
        heavy = [item for item in items if item.get_closest_marker("heavy")]
        if heavy:
            config.hook.pytest_deselected(items=heavy)
            items[:] = [item for item in items if not item.get_closest_marker("heavy")]


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    # before the item's fixtures: a module fixture that reaches the network counts against it
    item._netguard_start = item.config._netguard_record.stat().st_size
    if item.get_closest_marker("network"):
        netguard.state["allowed"] = True
        item._netguard_env = {k: os.environ.pop(k, None) for k in (netguard.ENV, "PYTHONPATH")}
        parts = [p for p in (item._netguard_env["PYTHONPATH"] or "").split(os.pathsep) if p]
        if parts[1:]:
            os.environ["PYTHONPATH"] = os.pathsep.join(parts[1:])


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item, nextitem):
    if item.get_closest_marker("network"):
        netguard.state["allowed"] = False
        for key, value in item._netguard_env.items():
            if value is not None:
                os.environ[key] = value
        return
    with open(item.config._netguard_record) as f:
        f.seek(item._netguard_start)
        reached = f.read().split()
    if reached:
        pytest.fail(
            f"{item.nodeid} reached the network ({', '.join(reached[1::2])}): default tests stay on "
            "this machine; a test that needs the network is marked @pytest.mark.network",
            pytrace=False,
        )


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def tiny_folder():
    from robot_dift.presets import tiny_random_folder

    return tiny_random_folder()


@pytest.fixture(scope="session")
def tiny_components(tiny_folder):
    from robot_dift.backbone.sd import load_sd_components

    return load_sd_components(tiny_folder)
