"""GPU smoke tests (`pytest -m gpu`): the CUDA and bf16 paths the CPU suite cannot run.

They run wherever CUDA exists (deselected by default and skipped without it): one Stage I step and
one Stage II step in bf16 autocast, one closed-loop evaluation episode on the GPU, and the
paper-preset latency benchmark's fast rows. The meta-device tests (tests/test_meta_device.py)
catch tensors created on the wrong device on every machine; these check the real kernels.
"""

import json

import numpy as np
import pytest
import torch

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    from robot_dift.data.base import Episode
    from robot_dift.data.hdf5 import write_robomimic_hdf5

    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("gpu") / "demos.hdf5"
    eps = [
        Episode(
            actions=rng.uniform(-1, 1, (20, 4)).astype(np.float32),
            images={
                c: rng.integers(0, 256, (20, 64, 64, 3), dtype=np.uint8) for c in ("corner", "gripperPOV")
            },
            instruction="press the button",
        )
        for _ in range(2)
    ]
    write_robomimic_hdf5(path, eps, env_args={"env_name": "synthetic", "type": "test", "env_kwargs": {}})
    return str(path)


def _cfg(demo_file, out, stage, **kw):
    from robot_dift.presets import resolve_train

    overrides = {
        "run.steps": 1,
        "optim.batch_size": 4,
        "run.tracker": "none",
        "optim.mixed_precision": "bf16",
    }
    if stage == "stage1":
        overrides["distill.maps"] = ("us3", "us6", "us8")
    return resolve_train(stage, "tiny", data=(demo_file,), out=str(out), overrides=overrides, **kw)


def test_stage1_and_stage2_steps_on_cuda_in_bf16(demo_file, tmp_path):
    from robot_dift.train.stages import train

    s1 = train(_cfg(demo_file, tmp_path / "s1", "stage1"), progress=False)
    assert s1["steps"] == 1 and s1["skipped_steps"] == 0
    s2 = train(
        _cfg(demo_file, tmp_path / "s2", "stage2", encoder_source=str(tmp_path / "s1" / "backbone_ema")),
        progress=False,
    )
    assert s2["steps"] == 1 and s2["skipped_steps"] == 0
    rows = [json.loads(x) for x in (tmp_path / "s1" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss/total"]) for r in rows)


def test_one_eval_episode_on_cuda(tmp_path):
    import functools

    from helpers import tiny_policy

    from robot_dift.eval.rollout import evaluate
    from robot_dift.policy import load_policy

    tiny_policy().save_pretrained(tmp_path / "policy")
    result = evaluate(
        functools.partial(load_policy, str(tmp_path / "policy")),
        ["button-press-topdown-v3"],
        episodes=1,
        out_dir=tmp_path / "eval",
        max_steps=16,
        device="cuda",
        dtype="bf16",
        progress=False,
    )
    assert result["episodes_found"] == 1


def test_paper_preset_latency_fast_rows(tmp_path):
    from robot_dift.cli import main

    out = tmp_path / "latency.json"
    argv = ["bench", "latency", "--preset", "paper", "--weights", "random", "--views", "2", "--dtype", "bf16"]
    argv += ["--models", "robot_dift,dinov2_b14,policy_chunk", "--repeats", "3", "--out", str(out)]
    assert main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    assert rows and all(r.get("median_ms", 0) > 0 for r in rows if "median_ms" in r)
