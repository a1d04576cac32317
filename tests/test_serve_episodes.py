"""Episode boundaries on one connection: explicit reset, --reset-after-idle, the one-time warning,
and the stateless mode in which every request carries its own frames."""

import logging
import time

import numpy as np
import pytest
import torch
from helpers import tiny_policy

from robot_dift.constants import OBS_IMAGES, OBS_IS_PAD, OBS_STATE
from robot_dift.policy.history import ObservationHistory
from robot_dift.serve.client import PolicyClient, PolicyServerError
from robot_dift.serve.dummy import DummyPolicy, DummyPolicyConfig
from robot_dift.serve.server import ServerConfig, serve_in_background

CAMS = ("corner", "gripperPOV")
SIZE = 64


def obs(value: int, prompt: str = "push", **extra) -> dict:
    return {"images": {c: np.full((SIZE, SIZE, 3), value, np.uint8) for c in CAMS}, "prompt": prompt, **extra}


def random_obs(seed: int, prompt: str = "push") -> dict:
    rng = np.random.default_rng(seed)
    return {
        "images": {c: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS},
        "prompt": prompt,
    }


@pytest.fixture
def dummy():
    return DummyPolicy(DummyPolicyConfig(camera_names=CAMS, image_size=SIZE, use_state=True, state_dim=2))


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return tiny_policy(camera_names=CAMS).eval()


def seen(policy) -> list[int]:
    return policy.last_obs[OBS_IMAGES][0, :, 0, 0, 0, 0].tolist()


STATE = np.array([0.5, -0.5], np.float32)


# -- explicit and idle resets ---------------------------------------------------------------------
def test_a_reset_restarts_the_seeded_noise_so_episode_two_equals_a_fresh_connection(tiny):
    with serve_in_background(tiny, config=ServerConfig(seed=5)) as srv:
        with PolicyClient(port=srv.port) as fresh:
            want = fresh.infer(random_obs(3))["actions"]
        with PolicyClient(port=srv.port) as client:
            for k in (1, 2):
                client.infer(random_obs(k))
            leaked = client.infer(random_obs(3))["actions"]  # no reset: episode 1's frame and noise state
            client.reset()
            reply = client.infer(random_obs(3))
            assert reply["episode_start"] == "reset"
            np.testing.assert_array_equal(reply["actions"], want)
            client.infer(random_obs(1))
            np.testing.assert_array_equal(client.infer({**random_obs(3), "reset": True})["actions"], want)
    assert np.abs(leaked - want).max() > 1e-3  # what an unannounced episode boundary costs


def test_reset_after_idle_starts_a_new_episode(tiny, dummy):
    config = ServerConfig(seed=5, reset_after_idle_s=0.3)
    with serve_in_background(tiny, config=config) as srv:
        with PolicyClient(port=srv.port) as fresh:
            want = fresh.infer(random_obs(3))["actions"]
            assert fresh.get_server_metadata()["reset_after_idle_s"] == 0.3
        with PolicyClient(port=srv.port) as client:
            client.infer(random_obs(1))
            assert "episode_start" not in client.infer(random_obs(2))  # within the idle limit
            time.sleep(0.4)
            reply = client.infer(random_obs(3))
        assert reply["episode_start"] == "idle" and "warning" not in reply
        np.testing.assert_array_equal(reply["actions"], want)
        assert srv.server.stats["idle_resets"] == 1
    with serve_in_background(dummy, config=config) as srv, PolicyClient(port=srv.port) as client:
        client.infer(obs(10, state=STATE))
        client.infer(obs(20, state=STATE))
        assert seen(dummy) == [10, 20]
        time.sleep(0.4)
        client.observe(obs(30, state=STATE))  # an observe-only frame starts the episode just the same
        client.infer(obs(40, state=STATE))
        assert seen(dummy) == [30, 40] and dummy.last_obs[OBS_IS_PAD].tolist() == [[False, False]]


# -- the warning ----------------------------------------------------------------------------------
def test_a_prompt_change_without_reset_warns_once_per_connection(dummy, caplog):
    with serve_in_background(dummy) as srv:
        with caplog.at_level(logging.WARNING, logger="robot_dift.serve.episodes"):
            with PolicyClient(port=srv.port) as client:
                client.infer(obs(10, "push", state=STATE))
                reply = client.infer(obs(20, "pull", state=STATE))
                assert "prompt changed from 'push' to 'pull'" in reply["warning"]
                assert "reset" in reply["warning"] and len(reply["warning"]) < 600
                assert seen(dummy) == [10, 20]  # only a warning: the history is kept
                assert "warning" not in client.infer(obs(30, "push", state=STATE))  # once per connection
                client.reset()
                assert "warning" not in client.infer(obs(40, "open", state=STATE))
            with PolicyClient(port=srv.port) as other:  # a new connection may be warned again
                other.infer(obs(10, "push", state=STATE))
                assert "warning" in other.infer(obs(10, "pull", state=STATE))
        assert srv.server.stats["warnings"] == 2
    assert sum("prompt changed" in r.getMessage() for r in caplog.records) == 2


def test_an_idle_gap_without_reset_warns(dummy):
    with (
        serve_in_background(dummy, config=ServerConfig(warn_idle_s=0.3)) as srv,
        PolicyClient(port=srv.port) as c,
    ):
        c.infer(obs(10, state=STATE))
        assert "warning" not in c.infer(obs(20, state=STATE))
        time.sleep(0.4)
        reply = c.observe(obs(30, state=STATE))
        assert "s passed since the previous reply (warn_idle_s=0.3)" in reply["warning"]


def test_idle_warning_can_be_switched_off(dummy):
    with (
        serve_in_background(dummy, config=ServerConfig(warn_idle_s=None)) as srv,
        PolicyClient(port=srv.port) as c,
    ):
        c.infer(obs(10, state=STATE))
        time.sleep(0.2)
        assert "warning" not in c.infer(obs(20, state=STATE))


# -- stateless mode -------------------------------------------------------------------------------
def stack(values, prompt="push", states=None) -> dict:
    images = {c: np.stack([np.full((SIZE, SIZE, 3), v, np.uint8) for v in values]) for c in CAMS}
    out = {"images": images, "prompt": prompt}
    if states is not None:
        out["state"] = np.asarray(states, np.float32)
    return out


def test_stateless_requests_carry_their_own_frames(dummy):
    with (
        serve_in_background(dummy, config=ServerConfig(stateless=True)) as srv,
        PolicyClient(port=srv.port) as c,
    ):
        meta = c.get_server_metadata()
        assert meta["stateless"] is True and meta["max_frames_per_request"] == 2
        reply = c.infer(stack([10, 20], states=[[0, 1], [2, 3]]))
        assert seen(dummy) == [10, 20] and dummy.last_obs[OBS_IS_PAD].tolist() == [[False, False]]
        assert dummy.last_obs[OBS_STATE][0].tolist() == [[0, 1], [2, 3]] and "episode_start" not in reply
        c.infer(obs(30, state=STATE))  # one (h, w, 3) frame: an episode's first, padded
        assert seen(dummy) == [30, 30] and dummy.last_obs[OBS_IS_PAD].tolist() == [[True, False]]
        c.infer(stack([40], states=[STATE]))  # a stack of one is the same
        assert seen(dummy) == [40, 40]
        c.infer(obs(50, "another task", state=STATE))  # nothing kept: nothing to warn about
        for bad, match in [
            ({**obs(1, state=STATE), "infer": False}, "keeps no frames"),
            (stack([1, 2, 3], states=[STATE] * 3), r"send 1\.\.2 \(To\) frames"),
            (stack([1, 2], states=[STATE]), r"\(2, Ds\), one row per frame"),
            (
                {
                    **stack([1, 2], states=[STATE] * 2),
                    "images": {
                        CAMS[0]: stack([1])["images"][CAMS[0]],
                        CAMS[1]: stack([1, 2])["images"][CAMS[1]],
                    },
                },
                "the same number of frames",
            ),
        ]:
            with pytest.raises(PolicyServerError, match=match):
                c.infer(bad)
        assert c.reset() is None  # a reset is harmless (there is nothing to forget)


def test_stateless_with_a_seed_plans_every_request_as_an_episode_start(tiny):
    reference = ObservationHistory.for_policy(tiny)
    a, b = random_obs(1), random_obs(2)
    request = {"images": {c: np.stack([a["images"][c], b["images"][c]]) for c in CAMS}, "prompt": "push"}
    with serve_in_background(tiny, config=ServerConfig(stateless=True, seed=9)) as srv:
        with PolicyClient(port=srv.port) as c:
            first, second = c.infer(request)["actions"], c.infer(request)["actions"]
    np.testing.assert_array_equal(first, second)  # nothing carried over between requests
    reference.append(a["images"])
    reference.append(b["images"])
    with torch.inference_mode():
        want = tiny.predict_trajectory(reference.batch("push"), torch.Generator().manual_seed(9))[0, 1:]
    np.testing.assert_allclose(first, want.numpy(), atol=1e-5, rtol=0)


def test_a_stack_sent_to_a_server_that_keeps_history_is_refused_with_a_hint(dummy):
    with serve_in_background(dummy) as srv, PolicyClient(port=srv.port) as c:
        with pytest.raises(PolicyServerError, match="started with --stateless"):
            c.infer(stack([1, 2], states=[STATE] * 2))
        assert c.infer(obs(1, state=STATE))["actions"].shape == (15, 4)


def test_stateless_rejects_idle_reset():
    with pytest.raises(ValueError, match="no effect on a stateless server"):
        ServerConfig(stateless=True, reset_after_idle_s=1.0)


def test_our_broker_gives_a_stateless_server_the_frames_a_stateful_one_keeps(dummy):
    from robot_dift.serve.client import ActionChunkBroker

    seen_by_mode = {}
    for stateless in (False, True):
        with (
            serve_in_background(dummy, config=ServerConfig(stateless=stateless)) as srv,
            PolicyClient(port=srv.port) as client,
        ):
            broker = ActionChunkBroker(client, action_horizon=3)
            plans = []
            for episode in range(2):
                broker.reset()
                for t in range(7):
                    broker.infer(obs(10 * episode + t, state=STATE + t))
                    if t % 3 == 0:  # a re-plan step
                        plans.append((seen(dummy), dummy.last_obs[OBS_STATE][0, :, 0].tolist()))
        seen_by_mode[stateless] = plans
    assert seen_by_mode[True] == seen_by_mode[False]
    assert seen_by_mode[True][:3] == [([0, 0], [0.5, 0.5]), ([2, 3], [2.5, 3.5]), ([5, 6], [5.5, 6.5])]
    assert seen_by_mode[True][3][0] == [10, 10]  # episode 2 starts afresh
