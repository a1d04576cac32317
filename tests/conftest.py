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
# measured durations, docs/measured/test_suite.md) mark the rest. A whole module listed here is not
# even imported by --fast.
HEAVY = (
    # whole modules: each test drives a path end to end (MetaWorld episodes, training runs, ONNX
    # export, subprocess commands, servers with real policies)
    "tests/test_bench_eval.py",
    "tests/test_demos.py",
    "tests/test_diagnose_groundtruth.py",
    "tests/test_diagnose_kinds.py",
    "tests/test_encoders_pipeline.py",
    "tests/test_eval_rollout.py",
    "tests/test_export_onnx.py",
    "tests/test_latent_tiny.py",
    "tests/test_meta_device.py",
    "tests/test_quickstart.py",
    "tests/test_serve_cli.py",
    "tests/test_serve_metaworld.py",
    "tests/test_sim_speed.py",
    "tests/test_teacher_phases.py",
    "tests/test_train.py",
    # single tests of 3 s and more (under load ~20) in modules whose other tests are fast
    "tests/test_backbone_io.py::test_extract_cli",
    "tests/test_backbone_io.py::test_extract_gives_byte_identical_files",
    "tests/test_backbone_io.py::test_save_pretrained_folder_loads_through_the_paper_path",
    "tests/test_bench_latency.py::test_worker_measures_the_requested_rows_inline",
    "tests/test_bench_latency.py::test_config_validation_and_jobs",
    "tests/test_bench_latency.py::test_vit_onnx_rows_inline",
    "tests/test_bench_latency.py::test_robot_dift_s_rows_inline",
    "tests/test_bench_latency.py::test_vit_worker_rows_and_error_reporting",
    "tests/test_bench_latency.py::test_a_bf16_row_on_a_cpu_without_native_bf16_is_marked_emulated",
    "tests/test_bench_report.py::test_report_joins_every_source_by_policy",
    "tests/test_bench_report.py::test_report_errors_and_cli",
    "tests/test_cli_errors.py::test_a_real_process_prints_what_the_in_process_run_prints",
    "tests/test_diagnose_grid.py::test_every_grid_backbone_runs_through_the_cli",
    "tests/test_encoders_registry.py::test_bf16_weights_take_fp32_images",
    "tests/test_inference.py::test_bf16_error_of_features_and_actions_is_bounded",
    "tests/test_inference.py::test_session_equals_predict_trajectory",
    "tests/test_serve_access.py::test_cli_reads_the_key_file_and_refuses_a_bad_one",
    "tests/test_serve_batching.py::test_batched_serving_gives_each_robot_its_unbatched_actions",
    "tests/test_serve_fuzz.py::test_fuzz_thousands_of_messages_then_a_valid_request_is_served",
    "tests/test_serve_limits.py::test_hostile_in_limit_messages_stall_no_other_client_and_grow_no_memory",
    "tests/test_serve_load.py::test_tiny_policy_is_served_through_the_deployed_path",
    "tests/test_serve_load.py::test_dummy_run_compares_batched_with_unbatched",
    "tests/test_grid_stats.py::test_the_committed_run_re_reports_with_the_same_counts",
    "tests/test_sim_env.py::test_reset_frame_shows_the_new_layout",
    "tests/test_sim_env.py::test_rendered_geoms_land_where_the_camera_model_projects_them",
    "tests/test_teacher_pretrain.py::test_interrupted_run_resumes_and_continues_to_more_steps",
)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Every test module starts on one torch thread, whatever an earlier module's in-process command set
    (train, eval and the teacher set their own): tiny models gain nothing from intra-op threads, and on a
    shared, oversubscribed CPU OpenMP's spinning threads made such tests ~100x slower (43 s -> 3 s)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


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


def pytest_runtest_logreport(report):
    # ROBOT_DIFT_TEST_TIMES=FILE: each phase's seconds as it ends (an interrupted run still tells
    # where its time went; --durations prints only at the end)
    path = os.environ.get("ROBOT_DIFT_TEST_TIMES")
    if path and not os.environ.get("PYTEST_XDIST_WORKER"):
        with open(path, "a") as f:
            f.write(f"{report.duration:.2f}\t{report.when}\t{report.outcome}\t{report.nodeid}\n")


@pytest.fixture
def cpu_bf16(monkeypatch):
    """Make this CPU report native bf16 (True: AMX) or not (False: AVX2 only), as the plan sees it."""

    def set_to(native: bool) -> None:
        monkeypatch.setattr("torch.cpu._is_amx_tile_supported", lambda: native)
        monkeypatch.setattr("torch.cpu._is_avx512_bf16_supported", lambda: False)

    return set_to


@pytest.fixture
def archived_cpu(cpu_bf16):
    """The CPU of the 2026-12-21 run, whose cells are archived: its teacher ran the VAE in bf16 (AMX)."""
    cpu_bf16(True)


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
