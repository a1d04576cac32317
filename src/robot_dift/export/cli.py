"""`robot-dift export-onnx`: a saved Robot-DIFT policy's deployed path as ONNX graphs.

    robot-dift export-onnx --policy runs/stage2/policy --out runs/stage2/policy_onnx
    python -c "from robot_dift.export.onnx_runtime import OnnxPolicy; OnnxPolicy('runs/stage2/policy_onnx')"

Needs the `onnx` extra (pip install 'robot-dift[onnx]': onnx, onnxruntime, onnxscript). See
robot_dift.export.onnx for the graphs and docs/deployment.md for measured times.
"""

from __future__ import annotations

import argparse
import json

from robot_dift.export import onnx as X


def run(args: argparse.Namespace) -> int:
    graphs = tuple(g for g in args.graphs.split(",") if g) if args.graphs else X.GRAPHS
    manifest = X.export_onnx(
        args.policy, args.out, args.opset, args.exporter, graphs, verify=not args.no_verify
    )
    print(json.dumps({k: manifest[k] for k in ("graphs", "parity") if k in manifest}, indent=2))
    print(f"wrote {args.out}")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export-onnx",
        help="export a saved policy's deployed path to ONNX (ONNX Runtime: OnnxPolicy)",
        description=__doc__ + "\n" + (X.__doc__ or ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--policy", required=True, help="saved policy folder (robot-dift train stage2 -> <out>/policy)"
    )
    p.add_argument("--out", required=True, help="folder for the .onnx files and onnx_policy.json")
    p.add_argument(
        "--opset", type=int, default=X.DEFAULT_OPSET, help=f"ONNX opset (default {X.DEFAULT_OPSET})"
    )
    p.add_argument(
        "--exporter",
        choices=("auto", "dynamo", "torchscript"),
        default="auto",
        help="torch exporter: dynamo (torch.export), torchscript, or auto (dynamo, else torchscript)",
    )
    p.add_argument("--graphs", help=f"comma-separated subset of {', '.join(X.GRAPHS)} (default all)")
    p.add_argument("--no-verify", action="store_true", help="skip the ONNX Runtime vs torch parity check")
    p.set_defaults(func=run)
