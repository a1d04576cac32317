"""Every command fails the way a user can act on: exit code 2, one line on stderr naming the bad value,
no traceback, and no network retries when the hub is off (issue: "Every command fails the way `train` does").

Each case runs the real command line in a subprocess, as a user would (HF_HUB_OFFLINE=1: a hub id
must fail at once, naming what to download).
"""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

BAD_SPEC = """
name = "bad"
[tasks]
target = ["handle-press-v3"]
[[arms]]
name = "x"
encoder = "dinov9"
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from PIL import Image

    from robot_dift.data.base import Episode
    from robot_dift.data.hdf5 import write_robomimic_hdf5

    root = tmp_path_factory.mktemp("cli_errors")
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(root / "img.png")
    rng = np.random.default_rng(0)
    ep = Episode(
        actions=rng.uniform(-1, 1, (18, 4)).astype(np.float32),
        images={"corner": rng.integers(0, 256, (18, 32, 32, 3), dtype=np.uint8)},
        instruction="push",
    )
    write_robomimic_hdf5(
        root / "d.hdf5", [ep], env_args={"env_name": "synthetic", "type": "t", "env_kwargs": {}}
    )
    (root / "bad.toml").write_text(BAD_SPEC)
    return root


# (name, argv with {root}, text the one error line must contain)
CASES = [
    ("encoders: unknown option", ["encoders", "--jsn"], "--jsn"),
    ("extract: missing image", ["extract", "{root}/nope.png", "--out", "{root}/f.st"], "nope.png"),
    (
        "extract: unknown encoder",
        ["extract", "{root}/img.png", "--encoder", "dinov9", "--out", "f"],
        "dinov9",
    ),
    (
        "extract: hub id offline",
        ["extract", "{root}/img.png", "--preset", "paper", "--out", "{root}/f"],
        "hf download",
    ),
    ("extract: bad size", ["extract", "{root}/img.png", "--size", "abc", "--out", "f"], "abc"),
    (
        "demos: unknown task",
        ["demos", "--tasks", "peg-insert-sid-v3", "--episodes", "1", "--out", "{root}/d"],
        "peg-insert-sid-v3",
    ),
    (
        "demos: out of range",
        ["demos", "--tasks", "reach-v3", "--episodes", "0", "--out", "{root}/d2"],
        "episodes",
    ),
    ("eval: missing policy", ["eval", "--policy", "{root}/nope", "--out", "{root}/e"], "nope"),
    ("eval: wrong type", ["eval", "--policy", "scripted-expert", "--episodes", "abc", "--out", "e"], "abc"),
    (
        "eval: hub id offline",
        ["eval", "--policy", "robot-dift/no-such-policy", "--out", "{root}/e"],
        "robot-dift/no-such-policy",
    ),
    (
        "eval: missing simulator",
        [
            "eval",
            "--policy",
            "scripted-expert",
            "--suite",
            "libero-10",
            "--episodes",
            "1",
            "--out",
            "{root}/e2",
        ],
        "libero",
    ),
    (
        "eval: bad batch",
        ["eval", "--policy", "scripted-expert", "--batch-episodes", "0", "--out", "{root}/e3"],
        "batch_episodes",
    ),
    ("serve: missing policy", ["serve", "--policy", "{root}/nope"], "nope"),
    ("serve: bad port", ["serve", "--dummy-policy", "--port", "-5"], "-5"),
    ("bench latency: bad views", ["bench", "latency", "--views", "3", "--out", "{root}/l.json"], "views"),
    (
        "bench eval: missing policy",
        ["bench", "eval", "--policy", "{root}/nope", "--out", "{root}/b.json"],
        "nope",
    ),
    (
        "pretrain-teacher: missing data",
        ["pretrain-teacher", "--data", "{root}/nope.hdf5", "--out", "{root}/t"],
        "nope.hdf5",
    ),
    (
        "pretrain-encoder: missing data",
        [
            "pretrain-encoder",
            "--objective",
            "dino",
            "--data",
            "{root}/nope.hdf5",
            "--out",
            "{root}/t2",
            "--time-budget",
            "5",
        ],
        "nope.hdf5",
    ),
    (
        "train: missing data",
        ["train", "stage1", "--data", "{root}/nope.hdf5", "--out", "{root}/r"],
        "nope.hdf5",
    ),
    (
        "train: bad lr",
        ["train", "stage1", "--data", "{root}/d.hdf5", "--out", "{root}/r", "--lr", "-1"],
        "lr=-1",
    ),
    (
        "train: stage1-only option",
        [
            "train",
            "stage2",
            "--encoder",
            "clip",
            "--data",
            "{root}/d.hdf5",
            "--out",
            "{root}/r",
            "--lambda-0",
            "0.5",
        ],
        "lambda_0",
    ),
    (
        "train: hub id offline",
        [
            "train",
            "stage2",
            "--encoder",
            "dinov2",
            "--encoder-source",
            "facebook/dinov2-base",
            "--data",
            "{root}/d.hdf5",
            "--out",
            "{root}/r2",
        ],
        "facebook/dinov2-base",
    ),
    ("train: missing config", ["train", "stage1", "--config", "{root}/nope.json"], "nope.json"),
    (
        "train: unknown field",
        ["train", "stage1", "--data", "{root}/d.hdf5", "--out", "{root}/r", "--set", "optm.lr=1"],
        "optm",
    ),
    ("quickstart: unknown task", ["quickstart", "--target-tasks", "nope-v3", "--dry-run"], "nope-v3"),
    ("grid: unknown spec", ["grid", "--spec", "cpu-tabel1"], "cpu-tabel1"),
    ("grid: bad spec", ["grid", "--spec", "{root}/bad.toml", "--dry-run"], "dinov9"),
    ("grid: bad seeds", ["grid", "--spec", "cpu-table1", "--seeds", "0,7", "--dry-run"], "--seeds"),
    (
        "grid: missing latency file",
        ["grid", "--spec", "cpu-table1", "--out", "{root}/g", "--latency", "{root}/nope.json"],
        "nope.json",
    ),
    (
        "diagnose: unknown encoder",
        ["diagnose", "correspondence", "--encoders", "encoder:dinov9", "--out", "{root}/dg"],
        "dinov9",
    ),
    ("bench sim: wrong type", ["bench", "sim", "--sizes", "abc", "--out", "{root}/s.json"], "abc"),
    ("bench load: out of range", ["bench", "load", "--clients", "0", "--out", "{root}/ld.json"], "clients"),
]


@pytest.mark.parametrize("name, argv, needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gets_one_line_and_exit_code_2(name, argv, needle, files):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "ROBOT_DIFT_DEBUG": "", "PYTHONWARNINGS": "ignore"}
    env.pop("ROBOT_DIFT_DEBUG")
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "robot_dift.cli", *(a.format(root=files) for a in argv)],
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    seconds = time.perf_counter() - start
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert len(lines) == 1, lines
    assert needle in lines[0], lines[0]
    assert "Retrying" not in proc.stderr and seconds < 120  # offline: no retry loop
