"""`robot-dift bench <benchmark>`: latency, evaluation, report, simulator speed, server load, training throughput.

    robot-dift bench latency --preset tiny --out runs/bench/latency.json
    robot-dift bench eval --policy runs/quickstart/stage2/policy --out runs/bench/eval_speed.json
    robot-dift bench report --out runs/report --success robot-dift=runs/eval --latency robot-dift=l.json:policy_chunk
    robot-dift bench sim --out runs/bench/sim_speed.json
    robot-dift bench load --out runs/bench/server_load.json
    robot-dift bench train --data demos.hdf5 --out runs/bench/train_speed.json

Every benchmark registers its own subcommand (`register_cli`) in the module that implements it.
"""

from __future__ import annotations

import argparse

from robot_dift.bench import eval_speed, latency, report, server_load, sim_speed, student_cost, train_speed

BENCHMARKS = (latency, eval_speed, report, sim_speed, server_load, train_speed, student_cost)


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        help="benchmarks (latency, evaluation, report, simulator speed, server load, training throughput)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="benchmark", required=True)
    for module in BENCHMARKS:
        module.register_cli(sub)
