"""Closed-loop evaluation: observation windows, chunked execution, success, resume, sharding."""

import functools
import json

import av
import numpy as np
import pytest
import torch

from robot_dift.cli import main
from robot_dift.constants import OBS_IMAGES, OBS_IS_PAD, OBS_STATE, TASK
from robot_dift.eval import rollout
from robot_dift.eval.expert_policy import ScriptedExpertPolicy
from robot_dift.eval.rollout import build_obs_batch, evaluate, read_records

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
        return torch.full((1, self.horizon, self.action_dim), self.value)

    def predict_action_chunk(self, obs, generator=None):
        self.calls += 1
        self.batches.append(obs)
        start = self.n_obs_steps - 1
        return self.predict_trajectory(obs)[:, start : start + self.n_action_steps]


def _obs(value, state):
    return {
        "obs": {
            "images": {
                "corner": np.full((4, 4, 3), value, np.uint8),
                "gripperPOV": np.zeros((4, 4, 3), np.uint8),
            },
            "state": np.full(4, state, np.float32),
        },
        "env_state": None,
    }


def test_obs_batch_orders_views_and_pads_the_first_step():
    policy = ConstantPolicy()
    first = _obs(7, 1.0)
    batch = build_obs_batch([first, first], 1, policy, "do it")
    assert batch[OBS_IMAGES].shape == (1, 2, 2, 3, 4, 4) and batch[OBS_IMAGES].dtype == torch.uint8
    assert (
        batch[OBS_IMAGES][0, :, 1].eq(7).all() and batch[OBS_IMAGES][0, :, 0].eq(0).all()
    )  # policy's view order
    assert batch[OBS_IS_PAD].tolist() == [[True, False]]
    assert batch[OBS_STATE].shape == (1, 2, 4) and batch[TASK] == ["do it"]
    batch = build_obs_batch([first, _obs(9, 2.0)], 2, policy, "do it")
    assert batch[OBS_IS_PAD].tolist() == [[False, False]]
    assert batch[OBS_STATE][0, :, 0].tolist() == [1.0, 2.0]  # oldest first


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
    with pytest.raises(ValueError, match=r"returned shape \(1, 4, 7\)"):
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
    assert "is not a directory" in capsys.readouterr().err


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
