"""Small builders shared by the tests (tiny preset, the same resolution path the commands use)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from robot_dift.constants import OBS_IMAGES, TASK

REPO = Path(__file__).resolve().parents[1]
# the committed 2026-12-21 grid run (its reports), and its specs as they stood in that run's regime, kept
# beside them when the shipped cpu-table1 / cpu-table2 moved regime (2026-12-25): a fixed shape for the tests
# of that run's reports and for hand-made cells (7 / 10 arms, 3 seeds, its three tasks)
COMMITTED_RUN = REPO / "docs/measured/grid/run-2026-12-21"
COMMITTED_RUN_SPECS = {name: COMMITTED_RUN / f"{name}.toml" for name in ("cpu-table1", "cpu-table2")}


def tiny_policy_config(
    encoder: str = "robot-dift", readout: str = "s2fpn", encoder_fields=None, **fields: Any
):
    from robot_dift.presets import resolve_encoder, resolve_policy

    source = fields.pop("encoder_source", None)
    enc = resolve_encoder("tiny", encoder, source, **(encoder_fields or {}))
    return resolve_policy("tiny", enc, readout, **fields)


def tiny_policy(encoder: str = "robot-dift", readout: str = "s2fpn", encoder_fields=None, **fields: Any):
    from robot_dift.policy.policy import RobotDiftPolicy

    return RobotDiftPolicy(tiny_policy_config(encoder, readout, encoder_fields, **fields))


def tiny_obs(b: int = 2, views: int = 2, to: int = 2, size: int = 64, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        OBS_IMAGES: torch.randint(0, 256, (b, to, views, 3, size, size), dtype=torch.uint8, generator=g),
        TASK: ["press the button", "insert the peg", "open the drawer", "close the drawer"][:b],
    }


def run_cli(argv: list[str]) -> tuple[int, str]:
    """`robot-dift ARGV` in this process, through the real `robot_dift.cli.main`: (exit code, stderr).

    The exit code is the one the interpreter would give a `robot-dift` process: `main`'s return
    value, or a `SystemExit`'s code (None -> 0, an int as is, any other value printed to stderr with
    exit code 1, as Python does). Anything else escaping `main` is a traceback the user would see,
    and propagates. stderr is captured at file-descriptor level (C libraries' warnings included) by
    the caller's `capfd`; this returns only what `main` wrote to `sys.stderr`. The process state a
    command may set on its way to failing (root logging handlers, the websockets logger level,
    torch threads and default dtype, environment, working directory) is put back afterwards.
    """
    import io
    import logging
    import os
    import sys
    import warnings
    from contextlib import redirect_stderr, redirect_stdout

    from robot_dift import cli

    root, ws = logging.getLogger(), logging.getLogger("websockets")
    saved = (list(root.handlers), root.level, ws.level, torch.get_num_threads(), torch.get_default_dtype())
    env, cwd = dict(os.environ), os.getcwd()
    err, out = io.StringIO(), io.StringIO()
    try:
        with warnings.catch_warnings(), redirect_stderr(err), redirect_stdout(out):
            warnings.simplefilter("ignore")  # the subprocess cases ran with PYTHONWARNINGS=ignore
            try:
                code = cli.main(list(argv))
            except SystemExit as exit_:
                if exit_.code is None or isinstance(exit_.code, int):
                    code = exit_.code or 0
                else:
                    print(exit_.code, file=sys.stderr)
                    code = 1
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
        ws.setLevel(saved[2])
        torch.set_num_threads(saved[3])
        torch.set_default_dtype(saved[4])
        os.environ.clear()
        os.environ.update(env)
        os.chdir(cwd)
    return int(code), err.getvalue()
