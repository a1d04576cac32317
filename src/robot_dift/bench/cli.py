"""`robot-dift bench <benchmark>`: latency, simulator speed, server load, training throughput.

    robot-dift bench latency --preset tiny --out runs/bench/latency.json
    robot-dift bench eval --policy runs/quickstart/stage2/policy --out runs/bench/eval_speed.json
    robot-dift bench report --out runs/report --success robot-dift=runs/eval --latency robot-dift=l.json:policy_chunk
    robot-dift bench sim --out runs/bench/sim_speed.json            (robot_dift.bench.sim_speed)
    robot-dift bench load --out runs/bench/server_load.json         (robot_dift.bench.server_load)
    robot-dift bench train --data demos.hdf5 --out runs/bench/train_speed.json  (robot_dift.bench.train_speed)

`sim` and `load` hand their arguments to those modules' own command lines unchanged
(`robot-dift bench sim --help` prints theirs); each benchmark is imported only when it runs.
"""

from __future__ import annotations

import argparse
import importlib

# forwarded benchmarks: name -> (module with main(argv) -> int, summary)
FORWARDED = {
    "sim": ("robot_dift.bench.sim_speed", "MetaWorld env steps/s, demo and eval episodes/min"),
    "load": (
        "robot_dift.bench.server_load",
        "policy server throughput and p50/p99 latency, concurrent clients",
    ),
    "train": (
        "robot_dift.bench.train_speed",
        "Stage I / Stage II / reference samples/s with and without the feature caches",
    ),
}


def _forward(module_name: str):
    def run(args: argparse.Namespace) -> int:
        return int(importlib.import_module(module_name).main(list(args.argv)) or 0)

    return run


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    from robot_dift.bench import eval_speed, latency, report

    p = subparsers.add_parser(
        "bench",
        help="benchmarks (latency, simulator speed, server load, training throughput)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="benchmark", required=True, metavar="{latency,eval,report,sim,load,train}")
    latency.register_cli(sub)
    eval_speed.register_cli(sub)
    report.register_cli(sub)
    for name, (module_name, summary) in FORWARDED.items():
        q = sub.add_parser(
            name,
            help=f"{summary} (options: robot-dift bench {name} --help)",
            add_help=False,
            prefix_chars="+",
        )  # "+": every "-x" / "--help" is an argument for the forwarded module, not for this parser
        q.add_argument("argv", nargs="*", help=f"arguments for {module_name}")
        q.set_defaults(func=_forward(module_name))
