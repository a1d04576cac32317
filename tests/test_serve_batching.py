"""The deployed path behind the server, and batching: a real tiny RobotDiftPolicy loaded through
`load_served_policy` (prepare_for_inference), planned from per-connection histories in batched
forwards, gives each robot exactly the actions it would get alone."""

import threading

import numpy as np
import pytest
import torch
from helpers import tiny_policy

from robot_dift.constants import TASK
from robot_dift.policy import load_policy
from robot_dift.policy.history import ObservationHistory
from robot_dift.serve.client import PolicyClient, PolicyServerError
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig
from robot_dift.serve.server import ServerConfig, load_served_policy, serve_in_background

CAMS = ("corner", "gripperPOV")
PROMPT = "press the button"


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("policy") / "tiny"
    policy = tiny_policy(camera_names=CAMS, use_state=True, state_dim=3)
    policy.set_normalization([-2.0, -1.0, 0.0, 0.0], [2.0, 1.0, 1.0, 5.0], [-1.0, 0.0, -3.0], [1.0, 2.0, 3.0])
    policy.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def served(policy_dir):
    return load_served_policy(str(policy_dir), "fp32")


def frames(seed: int, n: int = 3) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [
        {
            "images": {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in CAMS},
            "prompt": PROMPT,
            "state": rng.normal(size=3).astype(np.float32),
        }
        for _ in range(n)
    ]


def test_serve_equals_predict_trajectory_for_the_same_observations_and_seed(served, policy_dir):
    reference = load_policy(policy_dir)  # the training-time path: no prepare, predict_trajectory on a batch
    episode = frames(0, 3)
    with (
        serve_in_background(served, config=ServerConfig(seed=7)) as srv,
        PolicyClient(port=srv.port) as client,
    ):
        got = [client.infer(obs)["actions"] for obs in episode]
    generator = torch.Generator().manual_seed(7)  # the server seeds each episode's generator so
    history = ObservationHistory.for_policy(reference)
    for obs, actions in zip(episode, got, strict=True):
        history.append(obs["images"], obs["state"])
        with torch.inference_mode():
            want = reference.predict_trajectory(history.batch(PROMPT), generator)[
                0, reference.n_obs_steps - 1 :
            ]
        np.testing.assert_allclose(actions, want.numpy(), atol=1e-5, rtol=0)
    assert served.inference_dtype == "fp32" and not any(p.requires_grad for p in served.parameters())


def _episodes(port: int, n_clients: int) -> tuple[list[list[np.ndarray]], list[list[int]]]:
    """n_clients robots at once, each its own 3-frame episode; their actions and batch sizes."""
    actions: list[list[np.ndarray]] = [[] for _ in range(n_clients)]
    batches: list[list[int]] = [[] for _ in range(n_clients)]
    clients = [PolicyClient(port=port) for _ in range(n_clients)]
    go = threading.Barrier(n_clients)

    def robot(i):
        go.wait()
        for obs in frames(10 + i):
            reply = clients[i].infer(obs)
            actions[i].append(reply["actions"])
            batches[i].append(reply["server_timing"]["batch_size"])

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for c in clients:
        c.close()
    return actions, batches


def test_batched_serving_gives_each_robot_its_unbatched_actions(served):
    n = 4
    # a long batch wait gathers all 4 robots' requests into one forward every time
    batched_config = ServerConfig(seed=3, max_batch=8, batch_wait_ms=500)
    with serve_in_background(served, config=batched_config) as srv:
        batched, batch_sizes = _episodes(srv.port, n)
        forwards = srv.server.stats["forwards"]
    with serve_in_background(served, config=ServerConfig(seed=3, max_batch=1)) as srv:
        alone = []
        for i in range(n):
            with PolicyClient(port=srv.port) as client:
                alone.append([client.infer(obs)["actions"] for obs in frames(10 + i)])
    assert max(max(b) for b in batch_sizes) == n and forwards < 3 * n, (batch_sizes, forwards)
    for i in range(n):
        for got, want in zip(batched[i], alone[i], strict=True):
            np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)  # row noise is its own generator's
    assert not np.allclose(batched[0][0], batched[1][0])  # different robots, different observations


class SelectiveFailure(DummyPolicy):
    """Raises when any row's prompt is "boom", and returns NaN for rows whose prompt is "nan"."""

    def predict_trajectory(self, obs, generator=None):
        if "boom" in obs[TASK]:
            raise RuntimeError("boom in the forward")
        out = super().predict_trajectory(obs, generator)
        nan = torch.tensor([t == "nan" for t in obs[TASK]])
        return torch.where(nan[:, None, None], torch.nan, out)


def test_a_faulty_row_fails_only_its_own_request():
    policy = SelectiveFailure(DummyPolicyConfig(camera_names=CAMS, image_size=64))
    prompts = ["boom", "nan", "fine", "also fine"]
    replies: dict[str, object] = {}
    with serve_in_background(policy, config=ServerConfig(batch_wait_ms=500)) as srv:
        clients = [PolicyClient(port=srv.port) for _ in prompts]
        go = threading.Barrier(len(prompts))

        def robot(i):
            obs = {**frames(i, 1)[0], "prompt": prompts[i]}
            obs.pop("state")
            go.wait()
            try:
                replies[prompts[i]] = clients[i].infer(obs)
            except PolicyServerError as err:
                replies[prompts[i]] = err

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(len(prompts))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for c in clients:
            c.close()
    assert isinstance(replies["boom"], PolicyServerError) and "boom in the forward" in str(replies["boom"])
    assert isinstance(replies["nan"], PolicyServerError) and "non-finite" in str(replies["nan"])
    for ok in ("fine", "also fine"):
        assert np.isfinite(replies[ok]["actions"]).all() and replies[ok]["server_timing"]["batch_size"] == 4


def _dummy_obs(value: int = 0) -> dict:
    return {"images": {c: np.full((64, 64, 3), value, np.uint8) for c in CAMS}, "prompt": PROMPT}


def test_batch_wait_is_bounded_and_a_lone_robot_never_waits():
    policy = DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=64))
    with serve_in_background(policy, config=ServerConfig(batch_wait_ms=300)) as srv:
        with PolicyClient(port=srv.port) as alone:
            assert alone.infer(_dummy_obs())["server_timing"]["queue_ms"] < 100  # no one else could come
            with PolicyClient(port=srv.port):  # a second robot connected, but silent
                queue_ms = alone.infer(_dummy_obs())["server_timing"]["queue_ms"]
    assert 250 <= queue_ms < 800  # waited for the silent one, at most batch_wait_ms (+ scheduling)


def test_max_batch_caps_the_rows_per_forward():
    policy = DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=64, compute_ms=50))
    sizes = []
    with serve_in_background(policy, config=ServerConfig(max_batch=2, batch_wait_ms=200)) as srv:
        clients = [PolicyClient(port=srv.port) for _ in range(5)]
        go = threading.Barrier(5)

        def robot(c):
            go.wait()
            for _ in range(2):
                sizes.append(c.infer(_dummy_obs())["server_timing"]["batch_size"])

        threads = [threading.Thread(target=robot, args=(c,)) for c in clients]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for c in clients:
            c.close()
    assert max(sizes) == 2 and len(sizes) == 10
