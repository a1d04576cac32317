"""Every command fails the way a user can act on: exit code 2, one line on stderr naming the bad value,
no traceback, and no network retries when the hub is off (issue: "Every command fails the way `train` does").

Each case runs the real command line, `robot_dift.cli.main(argv)`, in this process (a new process per
case cost 3-12 s of importing torch; tests/helpers.py `run_cli` gives the exit code the interpreter
would). Two cases also run as real `robot-dift` processes, as a user would, and must print exactly
what the in-process run printed. HF_HUB_OFFLINE=1 (tests/conftest.py): a hub id must fail at once,
naming what to download.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli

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


def _argv(argv, root):
    return [a.format(root=root) for a in argv]


def _check(code, stderr, seconds, needle):
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert "Traceback" not in stderr, stderr[-3000:]
    assert code == 2, (code, stderr[-2000:])
    assert len(lines) == 1, lines
    assert needle in lines[0], lines[0]
    assert "Retrying" not in stderr  # offline: no retry loop ...
    assert seconds is None or seconds < 120  # ... nor a silent one (a real process's wall time is the load's)
    return lines[0]


# cases about a missing package: hidden from the import system, whatever this machine has installed
HIDDEN = {"eval: missing simulator": ("libero",)}


@pytest.fixture(autouse=True)
def _user_env(monkeypatch, files):
    monkeypatch.delenv("ROBOT_DIFT_DEBUG", raising=False)  # it turns the one line into a traceback
    monkeypatch.chdir(files)  # a few cases name relative outputs (`--out f`): never in the checkout


def test_hub_is_offline():
    import huggingface_hub.constants

    assert huggingface_hub.constants.HF_HUB_OFFLINE, "the hub-id cases need HF_HUB_OFFLINE=1 at start-up"


@pytest.mark.parametrize("name, argv, needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gets_one_line_and_exit_code_2(name, argv, needle, files, capfd, monkeypatch):
    for module in HIDDEN.get(name, ()):
        monkeypatch.setitem(sys.modules, module, None)  # `import libero` raises ImportError
    import importlib

    from robot_dift.cli import COMMANDS

    importlib.import_module(COMMANDS[argv[0]][0])  # its imports are the machine's load, not the command's
    start = time.perf_counter()
    code, stderr = run_cli(_argv(argv, files))
    seconds = time.perf_counter() - start
    captured = capfd.readouterr()  # what C libraries wrote to fd 2, and any stray prints
    _check(code, stderr + captured.err, seconds, needle)


# two cases as real processes: a bad value through the installed console script (robot-dift demos
# imports no torch: 0.3 s of CPU), and an error raised deep in a command with the hub offline from a
# fresh interpreter's start (11 s of CPU: torch, diffusers, transformers)
SMOKE = {
    "demos: unknown task": [str(Path(sys.executable).with_name("robot-dift"))],
    "extract: hub id offline": [sys.executable, "-m", "robot_dift.cli"],
}


@pytest.mark.parametrize("name", sorted(SMOKE))
def test_a_real_process_prints_what_the_in_process_run_prints(name, files, capfd):
    _, argv, needle = next(c for c in CASES if c[0] == name)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(
        [*SMOKE[name], *_argv(argv, files)], capture_output=True, text=True, env=env, timeout=900
    )
    line = _check(proc.returncode, proc.stderr, None, needle)
    code, stderr = run_cli(_argv(argv, files))
    assert (code, [x for x in (stderr + capfd.readouterr().err).splitlines() if x.strip()]) == (2, [line])
