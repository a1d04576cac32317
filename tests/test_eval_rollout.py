"""Closed-loop evaluation: observation windows, chunked execution, success, resume, sharding."""

import functools
import json

import av
import numpy as np
import pytest
import torch

from robot_dift.cli import main
from robot_dift.constants import OBS_IMAGES, OBS_IS_PAD, TASK
from robot_dift.eval import rollout
from robot_dift.eval.expert_policy import ScriptedExpertPolicy
from robot_dift.eval.rollout import evaluate, read_records

TASK_NAME = "handle-press-v3"  # the expert needs ~30 steps


class ConstantPolicy:
    """Implements VisuomotorPolicy: always the same action; counts its calls."""

    camera_names = ("gripperPOV", "corner")
    image_size = 32
    use_state = True

    def __init__(self, n_obs_steps=2, horizon=8, n_action_steps=4, action_dim=4, value=0.0):
        self.n_obs_steps, self.horizon, self.n_action_steps = n_obs_steps, horizon, n_action_steps
        self.action_dim, self.value, self.calls, self.batches = action_dim, value, 0, []

    def reset(self):
        pass

    def predict_trajectory(self, obs, generator=None):
        self.calls += 1
        self.batches.append(obs)
        return torch.full((len(obs[TASK]), self.horizon, self.action_dim), self.value)

    def predict_action_chunk(self, obs, generator=None):
        start = self.n_obs_steps - 1
        return self.predict_trajectory(obs)[:, start : start + self.n_action_steps]


def test_failing_policy_runs_to_max_steps_in_chunks(tmp_path):
    policy = ConstantPolicy(n_action_steps=4)
    result = evaluate(lambda: policy, [TASK_NAME], episodes=1, out_dir=tmp_path, max_steps=10, progress=False)
    (rec,) = read_records(tmp_path)
    assert rec["success"] is False and rec["steps"] == 10 and rec["policy_calls"] == 3  # 4 + 4 + 2
    assert result["tasks"][TASK_NAME]["success_rate"] == 0.0
    first = policy.batches[0]
    assert first[OBS_IMAGES].shape == (1, 2, 2, 3, 32, 32) and first[OBS_IS_PAD].tolist() == [[True, False]]
    assert torch.equal(first[OBS_IMAGES][0, 0], first[OBS_IMAGES][0, 1])  # first frame repeated


def test_expert_through_the_protocol_succeeds_and_resumes(tmp_path):
    factory = functools.partial(ScriptedExpertPolicy, n_action_steps=1, image_size=32)
    first = evaluate(factory, [TASK_NAME], episodes=1, out_dir=tmp_path, max_steps=80, progress=False)
    assert first["tasks"][TASK_NAME]["success_rate"] == 1.0
    # a crash mid-write leaves a torn last line; the resume drops it and runs only episode 1
    with open(tmp_path / "episodes.jsonl", "a") as f:
        f.write('{"task": "handle-press-v3", "epis')
    second = evaluate(factory, [TASK_NAME], episodes=2, out_dir=tmp_path, max_steps=80, progress=False)
    assert second["run"]["new_episodes"] == 1
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in records] == [0, 1]
    assert all(r["success"] and r["layout_seed"] >= 2**31 for r in records)  # evaluation layouts
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["tasks"][TASK_NAME] == second["tasks"][TASK_NAME] and saved["complete"]
    md = (tmp_path / "results.md").read_text()
    assert "| Levers |" not in md and "| **Average** | 1.00 |" in md
    with pytest.raises(ValueError, match="max_steps: on disk 80 vs now 90"):
        evaluate(factory, [TASK_NAME], episodes=2, out_dir=tmp_path, max_steps=90, progress=False)


def test_ranks_take_round_robin_shares_and_rank0_merges(tmp_path, monkeypatch):
    factory = functools.partial(ScriptedExpertPolicy, n_action_steps=1, image_size=32)
    for rank in (1, 0):  # rank 1 finishes first; rank 0 then merges everything
        monkeypatch.setattr(rollout, "_distributed", lambda rank=rank: (rank, 2, None, lambda: None))
        result = evaluate(factory, [TASK_NAME], episodes=3, out_dir=tmp_path, max_steps=80, progress=False)
        assert result["run"]["new_episodes"] == (1 if rank == 1 else 2)
    rank1 = [json.loads(x)["episode"] for x in (tmp_path / "episodes.rank1.jsonl").read_text().splitlines()]
    assert rank1 == [1]
    merged = [json.loads(x)["episode"] for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(merged) == [0, 1, 2] and result["complete"]


def test_video_and_bad_chunks(tmp_path):
    factory = functools.partial(ScriptedExpertPolicy, n_action_steps=1, image_size=32)
    evaluate(factory, [TASK_NAME], episodes=1, out_dir=tmp_path, max_steps=80, video=True, progress=False)
    (rec,) = read_records(tmp_path)
    with av.open(str(tmp_path / rec["video"])) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == rec["steps"] + 1 and frames[0].shape == (32, 64, 3)
    with pytest.raises(ValueError, match=r"planned shape \(8, 7\) per episode"):
        evaluate(
            lambda: ConstantPolicy(action_dim=7),
            [TASK_NAME],
            episodes=1,
            out_dir=tmp_path / "bad",
            progress=False,
        )


def test_cli_rejects_unknown_suite_and_missing_policy(tmp_path, capsys):
    assert main(["eval", "--policy", "scripted-expert", "--suite", "mw-42", "--out", str(tmp_path)]) == 2
    assert "unknown suite 'mw-42'" in capsys.readouterr().err
    assert main(["eval", "--policy", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_two_workers_record_the_same_episodes(tmp_path):
    factory = functools.partial(ScriptedExpertPolicy, n_action_steps=1, image_size=32)
    kw = dict(episodes=2, max_steps=80, progress=False)
    one = evaluate(factory, [TASK_NAME, "coffee-button-v3"], out_dir=tmp_path / "one", **kw)
    two = evaluate(factory, [TASK_NAME, "coffee-button-v3"], out_dir=tmp_path / "two", workers=2, **kw)
    assert {t: s["success_rate"] for t, s in one["tasks"].items()} == {
        t: s["success_rate"] for t, s in two["tasks"].items()
    }
    key = lambda r: (r["task"], r["episode"], r["success"], r["steps"], r["layout_seed"])  # noqa: E731
    assert sorted(map(key, read_records(tmp_path / "one"))) == sorted(
        map(key, read_records(tmp_path / "two"))
    )


@pytest.mark.slow
def test_torchrun_two_ranks_share_and_merge(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    torchrun = Path(sys.executable).with_name("torchrun")
    argv = [
        str(torchrun),
        "--nproc_per_node",
        "2",
        "-m",
        "robot_dift.cli",
        "eval",
        "--policy",
        "scripted-expert",
        "--tasks",
        TASK_NAME,
        "--episodes",
        "3",
        "--size",
        "32",
        "--max-steps",
        "80",
        "--out",
        str(tmp_path),
    ]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ranks = [len((tmp_path / f"episodes.rank{r}.jsonl").read_text().splitlines()) for r in (0, 1)]
    assert ranks == [2, 1]  # round-robin over the 3 episodes
    merged = [json.loads(x)["episode"] for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(merged) == [0, 1, 2]
    assert json.loads((tmp_path / "results.json").read_text())["run"]["world_size"] == 2


def test_batched_episodes_render_only_the_frames_a_plan_reads(tmp_path):
    policy = ConstantPolicy(n_obs_steps=2, n_action_steps=4)
    evaluate(
        lambda: policy,
        [TASK_NAME],
        episodes=3,
        out_dir=tmp_path,
        max_steps=10,
        batch_episodes=3,
        progress=False,
    )
    records = read_records(tmp_path)
    assert [(r["steps"], r["policy_calls"]) for r in records] == [(10, 3)] * 3
    assert [len(b[TASK]) for b in policy.batches] == [3, 3, 3]  # one call plans for all three episodes
    for b in policy.batches[1:]:  # after 4 steps the window holds the frames of steps 3 and 4: both rendered
        assert b[OBS_IS_PAD].tolist() == [[False, False]] * 3
        assert not torch.equal(b[OBS_IMAGES][:, 0], b[OBS_IMAGES][:, 1])


def test_an_episode_does_not_depend_on_its_batch(tmp_path, monkeypatch):
    """Same seed, same result, whatever else shares the batch (tiny Robot-DIFT policy, per-episode noise):
    the executed actions agree to float rounding and the records are identical."""
    from helpers import tiny_policy

    from robot_dift.sim.metaworld_env import MetaWorldEnv

    executed: dict = {}
    real_step = MetaWorldEnv.step

    def step(self, action):
        executed.setdefault(self._run_name, {}).setdefault((self.task, self.episode), []).append(
            action.copy()
        )
        return real_step(self, action)

    monkeypatch.setattr(MetaWorldEnv, "step", step)

    policy = tiny_policy(camera_names=("corner", "gripperPOV")).eval()
    policy.save_pretrained(tmp_path / "policy")
    from robot_dift.policy import load_policy

    factory = functools.partial(load_policy, str(tmp_path / "policy"))
    kw = dict(episodes=3, max_steps=24, progress=False)
    tasks = [TASK_NAME, "button-press-topdown-v3"]
    for name, batch in (("one", 1), ("six", 6)):
        monkeypatch.setattr(MetaWorldEnv, "_run_name", name, raising=False)
        evaluate(factory, tasks, out_dir=tmp_path / name, batch_episodes=batch, **kw)
    assert set(executed["one"]) == set(executed["six"]) and len(executed["one"]) == 6
    for key in executed["one"]:
        a, b = np.stack(executed["one"][key]), np.stack(executed["six"][key])
        assert a.shape == b.shape == (24, 4)
        # the first plan differs only by the rounding of a batch-6 vs batch-1 forward; later plans see
        # frames that rounding moved through the closed loop (measured: up to ~3e-5 by step 24)
        np.testing.assert_allclose(a[:8], b[:8], atol=1e-5, rtol=0)
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=0)
    key = lambda r: (r["task"], r["episode"], r["success"], r["steps"], r["policy_calls"], r["layout_seed"])  # noqa: E731
    one, six = (
        sorted(map(key, read_records(tmp_path / "one"))),
        sorted(map(key, read_records(tmp_path / "six"))),
    )
    assert one == six and len(one) == 6


def test_a_worker_that_cannot_load_the_policy_reports_why(tmp_path):
    from robot_dift.policy import load_policy

    factory = functools.partial(load_policy, str(tmp_path / "no-policy"))
    with pytest.raises(FileNotFoundError, match="no-policy"):  # the worker's own error, not a broken pool
        evaluate(
            factory, [TASK_NAME], episodes=2, out_dir=tmp_path / "e", workers=2, max_steps=8, progress=False
        )


def test_chunks_keep_every_worker_busy_and_hold_whole_batches():
    # 2 tasks x 16 episodes, 2 workers, batch 8: one chunk per task would leave a worker idle while
    # the other runs the slow task alone; two chunks per worker split both tasks between them
    assert rollout.chunk_size(32, workers=2, batch=8) == 8
    assert rollout.chunk_size(100, workers=2, batch=8) == 24  # whole batches, at least 2 chunks per worker
    assert rollout.chunk_size(1000, workers=2, batch=8) == 32  # at most 4 batches: records stream back
    assert rollout.chunk_size(6, workers=2, batch=8) == 2  # fewer jobs than a batch: spread them
    assert rollout.chunk_size(1, workers=4, batch=8) == 1
    for n, w, b in ((32, 2, 8), (100, 2, 8), (7, 3, 4), (1000, 1, 16)):
        c = rollout.chunk_size(n, w, b)
        assert 1 <= c <= 4 * b and (c % b == 0 or c < b)
        assert -(-n // c) >= min(n, w)  # every worker gets work
