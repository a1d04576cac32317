import numpy as np
import pytest
import torch
from helpers import tiny_policy

from robot_dift.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_IS_PAD, OBS_STATE, TASK
from robot_dift.policy.history import ObservationHistory, collate
from robot_dift.policy.inference import plan_trajectories

CAMS = ("corner", "gripperPOV")


def _cams(value: int, size: int = 64) -> dict:
    return {cam: np.full((size, size, 3), value + v, np.uint8) for v, cam in enumerate(CAMS)}


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    p = tiny_policy(camera_names=CAMS, use_state=True, state_dim=3).eval()
    p.set_normalization([-2.0, -1.0, 0.0, 0.0], [2.0, 1.0, 1.0, 5.0], [-1.0, 0.0, -3.0], [1.0, 2.0, 3.0])
    return p


def test_first_frame_pads_the_window_and_the_mask_marks_it():
    h = ObservationHistory(3, CAMS, use_state=True, state_dim=2)
    h.append(_cams(10), state=[0.0, 1.0])
    assert len(h) == 1 and h.n_pad == 2
    b = h.batch("push")
    assert b[OBS_IMAGES].shape == (1, 3, 2, 3, 64, 64) and b[OBS_IMAGES].dtype == torch.uint8
    assert (b[OBS_IMAGES][0, :, 0] == 10).all() and (b[OBS_IMAGES][0, :, 1] == 11).all()
    assert b[OBS_IS_PAD].tolist() == [[True, True, False]]
    assert b[OBS_STATE].tolist() == [[[0.0, 1.0]] * 3] and b[TASK] == ["push"]
    h.append(_cams(20), state=[2.0, 3.0])
    h.append(_cams(30), state=[4.0, 5.0])
    h.append(_cams(40), state=[6.0, 7.0])
    b = h.batch("push")
    assert [int(b[OBS_IMAGES][0, t, 0, 0, 0, 0]) for t in range(3)] == [20, 30, 40]  # oldest first
    assert b[OBS_IS_PAD].tolist() == [[False, False, False]] and h.observed == 4
    h.reset()
    with pytest.raises(RuntimeError, match="no observation yet"):
        h.window  # noqa: B018


def test_collate_stacks_histories_and_privileged_state():
    hs = []
    for i in range(3):
        h = ObservationHistory(2, CAMS, use_env_state=True)
        for t in range(i + 1):
            h.append(_cams(10 * i + t), env_state=np.arange(5) + t)
        hs.append(h)
    b = collate(hs, ["a", "b", "c"])
    assert b[OBS_IMAGES].shape == (3, 2, 2, 3, 64, 64) and OBS_STATE not in b
    assert b[OBS_IS_PAD].tolist() == [[True, False], [False, False], [False, False]]
    assert b[OBS_ENV_STATE].shape == (3, 2, 5)
    for i, h in enumerate(hs):
        single = h.batch("abc"[i])
        assert torch.equal(b[OBS_IMAGES][i], single[OBS_IMAGES][0])


def test_history_input_errors():
    h = ObservationHistory(2, CAMS, use_state=True, state_dim=3)
    with pytest.raises(ValueError, match="uses proprioception"):
        h.append(_cams(0))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        h.append(_cams(0), state=[1.0, 2.0])
    with pytest.raises(ValueError, match="NaN or inf at indices \\[1\\]"):
        h.append(_cams(0), state=[1.0, np.nan, 2.0])
    with pytest.raises(KeyError, match="missing \\['gripperPOV'\\]"):
        h.append({"corner": _cams(0)["corner"]}, state=[0, 0, 0])
    h.append(_cams(0), state=[0, 0, 0])
    with pytest.raises(ValueError, match="image shape changed within an episode"):
        h.append(_cams(0, size=32), state=[0, 0, 0])
    with pytest.raises(ValueError, match="one task per history"):
        collate([h], ["a", "b"])
    with pytest.raises(ValueError, match="n_obs_steps must be >= 1"):
        ObservationHistory(0, CAMS)


def test_per_row_generators_make_rows_independent_of_the_batch(policy):
    e = policy.readout.out_dim
    cond = policy.conditioning(torch.randn(3, 2, e), torch.randn(3, 2, 3))  # (3, G)
    rows = policy.head.sample(cond, [torch.Generator().manual_seed(s) for s in (5, 6, 7)])
    for i, s in enumerate((5, 6, 7)):
        alone = policy.head.sample(cond[i : i + 1], torch.Generator().manual_seed(s))
        # the same initial noise; only float rounding of a batch-3 vs batch-1 forward differs (~2e-6)
        torch.testing.assert_close(rows[i : i + 1], alone, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="2 generators for a batch of 3"):
        policy.head.sample(cond, [torch.Generator(), torch.Generator()])


def test_plan_equals_predict_trajectory_and_embeds_each_frame_once(policy):
    rng = np.random.default_rng(0)
    hs, tasks = [], ["push the button", "open the drawer", "push the button"]
    for i in range(3):
        h = ObservationHistory.for_policy(policy)
        for _ in range(i + 1):
            imgs = {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in CAMS}
            h.append(imgs, state=rng.normal(size=3))
        hs.append(h)
    seeds = (1, 2, 3)
    got = plan_trajectories(policy, hs, tasks, [torch.Generator().manual_seed(s) for s in seeds])
    assert got.shape == (3, 16, 4)
    for i, h in enumerate(hs):
        with torch.inference_mode():
            want = policy.predict_trajectory(h.batch(tasks[i]), torch.Generator().manual_seed(seeds[i]))
        torch.testing.assert_close(got[i : i + 1], want, atol=1e-5, rtol=1e-5)
    # everything is embedded now: re-planning embeds nothing; a new frame embeds one frame per row
    _, new = policy.embed_histories(hs, tasks)
    assert new == 0
    for h in hs:
        h.append({c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in CAMS}, state=np.zeros(3))
    _, new = policy.embed_histories(hs, tasks)
    assert new == 3
