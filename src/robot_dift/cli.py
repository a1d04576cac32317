"""`robot-dift <command>`: a thin dispatcher.

Each command lives next to the code it drives and exposes `register_cli(subparsers)`, which adds
its parser and sets `func` (called with the parsed `argparse.Namespace`, returns an exit code).
Only the module of the command being run is imported, so `robot-dift --help` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from robot_dift.constants import PROG
from robot_dift.errors import CommandParser, run_command

# command -> (module exposing register_cli, one-line summary)
COMMANDS: dict[str, tuple[str, str]] = {
    "encoders": ("robot_dift.encoders.cli", "the encoder registry: names, maps, readouts, sources"),
    "extract": ("robot_dift.diagnose.extract", "named feature maps of images (any encoder) -> safetensors"),
    "demos": ("robot_dift.sim.cli", "scripted-expert MetaWorld demonstrations -> robomimic HDF5"),
    "eval": ("robot_dift.eval.cli", "closed-loop evaluation of a policy on a task suite"),
    "serve": ("robot_dift.serve.cli", "websocket policy server (openpi wire convention)"),
    "bench": ("robot_dift.bench.cli", "benchmarks (latency, simulator speed, server load)"),
    "pretrain-teacher": ("robot_dift.teacher.cli", "train the tiny LDM teacher (tiny preset)"),
    "pretrain-encoder": (
        "robot_dift.teacher.cli",
        "pretrain a stand-in ViT encoder (DINO) on simulator frames",
    ),
    "train": ("robot_dift.train.cli", "two-stage training: stage1 / stage2; the VLA: train vla"),
    "quickstart": ("robot_dift.quickstart", "the whole method at CPU scale, end to end"),
    "grid": (
        "robot_dift.grid.cli",
        "the paper's controlled comparisons: a resumable grid of arms x tasks x seeds",
    ),
    "diagnose": ("robot_dift.diagnose.cli", "correspondence diagnostics with simulator ground truth"),
    "submit": ("robot_dift.launch.submit", "one command as a Slurm job, one process per task (submitit)"),
    "export-onnx": ("robot_dift.export.cli", "a saved policy's deployed path as ONNX graphs (ONNX Runtime)"),
    "distill-latent-encoder": (
        "robot_dift.latent.cli",
        "distil a fast TAESD-style latent encoder from the VAE",
    ),
    "swap-latent-encoder": (
        "robot_dift.latent.cli",
        "put a fast latent encoder into a trained Robot-DIFT policy (no retraining)",
    ),
}

# (command, subcommand) -> the module that registers it instead of the command's own
SUBCOMMAND_MODULES: dict[tuple[str, ...], str] = {("train", "vla"): "robot_dift.vla.cli"}


def _top_parser() -> argparse.ArgumentParser:
    epilog = "commands:\n" + "\n".join(f"  {name:<18}{summary}" for name, (_, summary) in COMMANDS.items())
    parser = CommandParser(
        prog=PROG,
        description="Robot-DIFT command line. `robot-dift COMMAND --help` explains each command.",
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", nargs="?", help="one of: " + ", ".join(COMMANDS))
    return parser


def main(argv: list[str] | None = None) -> int:
    # the libraries' own load/save progress bars ("Loading weights", "Writing model shards") are
    # noise in a command's output; the project's bars (training, evaluation) are its own tqdm
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        parser = _top_parser()
        if argv and not argv[0].startswith("-"):
            parser.error(f"unknown command {argv[0]!r}; choose from: {', '.join(COMMANDS)}")
        parser.parse_args(argv)
        parser.print_help()
        return 0 if argv else 2
    module_name, summary = COMMANDS[argv[0]]
    module_name = SUBCOMMAND_MODULES.get(tuple(argv[:2]), module_name)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name and err.name.startswith("robot_dift"):
            print(f"robot-dift: command {argv[0]!r} is not available in this build ({err})", file=sys.stderr)
            return 2
        raise
    return run_command(module.register_cli, argv)


if __name__ == "__main__":
    sys.exit(main())
