"""`robot-dift encoders [--json]`: the encoder registry as a table (or JSON).

Each row: the registry name, its family (the paper's column groups), where paper-scale weights
come from, the maps it produces (with channels, read off the paper architecture on the meta
device: no weights needed), the readouts it can feed, whether it has a Teacher (Stage I) and what
Stage II does with it.
"""

from __future__ import annotations

import argparse
import json

from robot_dift.encoders.registry import ENCODERS, describe


def run(args: argparse.Namespace) -> int:
    rows = [describe(spec) for spec in ENCODERS.values()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    wn = max(len(r["name"]) for r in rows) + 2  # column widths: the longest name and family
    wf = max(len(r["family"]) for r in rows) + 2
    print(
        f"{'name':<{wn}}{'family':<{wf}}{'readouts':<28}{'stage I':<9}{'stage II':<9}{'maps (paper scale)'}"
    )
    for r in rows:
        maps = r["maps_paper_scale"] or {}
        shown = ", ".join(f"{k}:{v}" for k, v in list(maps.items())[:4]) + (" ..." if len(maps) > 4 else "")
        if r.get("unavailable"):
            shown = f"(unavailable: {r['unavailable'][:60]})"
        print(
            f"{r['name']:<{wn}}{r['family']:<{wf}}{','.join(r['readouts']):<28}"
            f"{'teacher' if r['stage1_teacher'] else '-':<9}{r['stage2']:<9}{shown}"
        )
    print("\nsources (paper scale): " + "; ".join(f"{r['name']}: {r['source']}" for r in rows if r["source"]))
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "encoders",
        help=__doc__.splitlines()[0],
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", action="store_true", help="print the registry as JSON")
    p.set_defaults(func=run)
