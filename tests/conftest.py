import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")  # transformers' "Loading weights" bars

import pytest  # noqa: E402
import torch  # noqa: E402


def pytest_configure(config):
    # tiny ops: one thread is as fast, and far faster when other processes load the 2 cores
    torch.set_num_threads(1)
    # tiny random component folders are written once per session, away from the user's cache
    if "ROBOT_DIFT_CACHE" not in os.environ:
        import tempfile

        os.environ["ROBOT_DIFT_CACHE"] = tempfile.mkdtemp(prefix="robot_dift_test_cache_")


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
