"""ONNX export of a saved policy's deployed path (`robot-dift export-onnx`).

    export_onnx("runs/stage2/policy", "runs/stage2/policy_onnx")    # -> the folder below
    policy = OnnxPolicy.from_export("runs/stage2/policy_onnx")       # robot_dift.export.onnx_runtime

Writes, in fp32 (what ONNX Runtime's CPU provider runs fastest):

    latents.onnx      images [0, 1] (N, 3, S, S) -> z0: the policy's latent encoder (VAE or tiny)
    backbone.onnx     z0 (M, V, c, h, w), caption embeddings (M, L, D), readout text tokens
                      (M, N_l, C_l) -> e (M, E): Student to the deepest read map -> S2-FPN -> readout
    denoiser.onnx     x_k (B, H, Da), k (B,), cond (B, G) -> eps: one call per DDIM step, the loop in Python
    sampler.onnx      x_K (B, H, Da), cond (B, G) -> x_0: the DDIM loop unrolled into the graph
    onnx_policy.json  the manifest: the source policy (config and normalisation are read from it),
                      the exporter used, opset, shapes, and the ONNX Runtime-vs-torch parity check

M and B are dynamic (frames / rows per call); V, the image size and the text length are fixed by
the policy. The text encoders stay in torch: they run once per instruction and are cached.
Exporter: torch's dynamo-based `torch.onnx.export(..., dynamo=True)` (needs onnxscript); if it
fails on a graph, the TorchScript exporter (`dynamo=False`) is tried and the manifest says which
one wrote each file.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from robot_dift.errors import UserFacingError
from robot_dift.export.graphs import BackboneGraph, DenoiserGraph, LatentGraph, SamplerGraph
from robot_dift.io_utils import write_json_atomic
from robot_dift.policy import load_policy
from robot_dift.policy.inference import prepare_for_inference

MANIFEST = "onnx_policy.json"
GRAPHS = ("latents", "backbone", "denoiser", "sampler")
DEFAULT_OPSET = 18
EXPORT_FORMAT = 1


class OnnxUnavailableError(UserFacingError, ImportError):
    """onnx / onnxruntime / onnxscript are not installed; the message names the extra to install."""


def require_onnx(what: str = "ONNX export") -> None:
    """Raise a clear ImportError naming the extra when onnx / onnxruntime / onnxscript are missing."""
    missing = []
    for module in ("onnx", "onnxruntime", "onnxscript"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        raise OnnxUnavailableError(
            f"{what} needs {', '.join(missing)}: pip install 'robot-dift[onnx]' (or pip install onnx "
            "onnxruntime onnxscript)"
        )


def _export_one(
    module: nn.Module,
    args: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    output_name: str,
    dynamic: dict[str, int],
    opset: int,
    exporter: str,
    optimize: bool = True,
) -> str:
    """Export `module` to `path`; returns the exporter that succeeded ("dynamo" / "torchscript")."""
    errors = []
    if exporter in ("auto", "dynamo"):
        from torch.export import Dim  # lazy: heavy (torch.export is imported on first use only)

        dims = {}
        batch = Dim("batch", min=1, max=4096)
        for name in input_names:
            dims[name] = {dynamic[name]: batch} if name in dynamic else None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    module,
                    args,
                    str(path),
                    dynamo=True,
                    opset_version=opset,
                    input_names=input_names,
                    output_names=[output_name],
                    dynamic_shapes=dims,
                    verbose=False,
                    external_data=True,
                    optimize=optimize,
                )
            return "dynamo"
        except Exception as err:  # fall back to the TorchScript exporter, say why
            errors.append(f"dynamo: {type(err).__name__}: {str(err)[:300]}")
            if exporter == "dynamo":
                raise
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)  # aten::_native_multi_head_attention has no ONNX op
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=input_names,
            output_names=[output_name],
            dynamic_axes={**{n: {d: "batch"} for n, d in dynamic.items()}, output_name: {0: "batch"}},
        )
    torch.backends.mha.set_fastpath_enabled(fastpath)
    if errors:
        print(
            f"{path.name}: the dynamo exporter failed ({errors[0]}); wrote it with the TorchScript exporter"
        )
    return "torchscript"


def example_inputs(policy: nn.Module, frames: int = 2, rows: int = 2, seed: int = 0) -> dict[str, tuple]:
    """Example (and parity-check) inputs of every graph for `policy` (random, seeded); batch sizes >= 2,
    as torch.export specialises a dimension of size 1."""
    g = torch.Generator().manual_seed(seed)
    v, s = len(policy.camera_names), policy.encoder.input_size
    images = torch.rand(frames * v, 3, s, s, generator=g)
    z0 = policy.encoder.deployed_latents()(images)  # (M V, c, h, w)
    texts = ["press the button", "open the drawer"] * frames
    text_emb = policy.encoder.text_embeddings(texts[:frames], frames)  # (M, L, D)
    tokens = policy.readout_text(texts[:frames])  # (M, N_l, C_l)
    head = policy.head
    cond_dim = head.unet.down_modules[0][0].cond_encoder[1].in_features - head.config.step_embed_dim
    x = torch.randn(rows, policy.horizon, policy.action_dim, generator=g)
    cond = torch.randn(rows, cond_dim, generator=g)
    k = torch.full((rows,), int(head.config.num_train_timesteps) // 2, dtype=torch.int64)
    return {
        "latents": (images,),
        "backbone": (z0.reshape(frames, v, *z0.shape[1:]), text_emb.float(), tokens.float()),
        "denoiser": (x, k, cond),
        "sampler": (x, cond),
    }


def export_onnx(
    policy_dir: str | os.PathLike,
    out: str | os.PathLike,
    opset: int = DEFAULT_OPSET,
    exporter: str = "auto",
    graphs: tuple[str, ...] = GRAPHS,
    verify: bool = True,
    optimize: bool = True,
) -> dict[str, Any]:
    """Export a saved policy's deployed path to ONNX files in `out`; returns the manifest.

    `optimize`: run onnxscript's graph optimiser after the dynamo export (ONNX Runtime optimises
    the graph again when it loads it; off saves export time)."""
    require_onnx()

    policy_dir = Path(policy_dir).resolve()
    policy = prepare_for_inference(load_policy(policy_dir), "fp32")
    return export_policy_onnx(policy, out, opset, exporter, graphs, verify, optimize, policy_dir)


def export_policy_onnx(
    policy: nn.Module,
    out: str | os.PathLike,
    opset: int = DEFAULT_OPSET,
    exporter: str = "auto",
    graphs: tuple[str, ...] = GRAPHS,
    verify: bool = True,
    optimize: bool = True,
    policy_dir: Path | None = None,
) -> dict[str, Any]:
    """Export a live fp32 RobotDiftPolicy (eval mode); `policy_dir` (recorded in the manifest) is the
    saved policy `OnnxPolicy.from_export` reads its config, normalisation and text encoders from."""
    require_onnx()
    if exporter not in ("auto", "dynamo", "torchscript"):
        raise ValueError(f"exporter={exporter!r}; allowed: auto, dynamo, torchscript")
    bad = [g for g in graphs if g not in GRAPHS]
    if bad or not graphs:
        raise ValueError(f"graphs {bad or '(none)'} unknown; choose from {', '.join(GRAPHS)}")
    if policy.encoder.deployed_unet() is None or policy.encoder.deployed_latents() is None:
        raise ValueError(
            f"export-onnx exports Robot-DIFT policies (an encoder whose deployed path is a latent input "
            f"stage and a single-pass U-Net: Encoder.deployed_latents, Encoder.deployed_unet); this one's "
            f"encoder is {policy.config.encoder.name!r}"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    modules = {
        "latents": LatentGraph(policy.encoder.deployed_latents()),
        "backbone": BackboneGraph(policy),
        "denoiser": DenoiserGraph(policy.head),
        "sampler": SamplerGraph(policy.head),
    }
    io = {
        "latents": (["images"], "z0", {"images": 0}),
        "backbone": (["z0", "text_emb", "text_tokens"], "emb", {"z0": 0, "text_emb": 0, "text_tokens": 0}),
        "denoiser": (["sample", "timestep", "cond"], "eps", {"sample": 0, "timestep": 0, "cond": 0}),
        "sampler": (["noise", "cond"], "actions", {"noise": 0, "cond": 0}),
    }
    inputs = example_inputs(policy)
    files: dict[str, Any] = {}
    for name in graphs:
        t0 = time.perf_counter()
        names, output, dynamic = io[name]
        with torch.no_grad():
            used = _export_one(
                modules[name].eval(),
                inputs[name],
                out / f"{name}.onnx",
                names,
                output,
                dynamic,
                opset,
                exporter,
                optimize,
            )
        files[name] = {
            "file": f"{name}.onnx",
            "inputs": names,
            "output": output,
            "exporter": used,
            "export_s": round(time.perf_counter() - t0, 1),
        }
    manifest = {
        "format": EXPORT_FORMAT,
        "policy": os.path.relpath(policy_dir, out.resolve()) if policy_dir else None,
        "policy_abs": str(policy_dir) if policy_dir else None,
        "opset": opset,
        "torch": torch.__version__,
        "dtype": "fp32",
        "views": len(policy.camera_names),
        "input_size": int(policy.encoder.input_size),
        "latent_encoder": getattr(policy.config.encoder, "latent_encoder", "vae"),
        "read_maps": list(policy.read_maps),
        "num_inference_steps": int(policy.head.config.num_inference_steps),
        "scheduler": {k: v for k, v in dict(policy.head.scheduler.config).items() if not k.startswith("_")},
        "graphs": files,
    }
    if verify:
        manifest["parity"] = check_parity(out, modules, inputs, graphs)
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


def ort_session(path: Path, threads: int | None = None):
    require_onnx("ONNX Runtime inference")
    import onnxruntime as ort  # lazy: optional dependency (robot-dift[onnx])

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


@torch.no_grad()
def check_parity(
    out: Path, modules: dict[str, nn.Module], inputs: dict[str, tuple], graphs
) -> dict[str, dict]:
    """Max |ORT - torch| and the torch output's max |value| per graph, on the example inputs."""
    result = {}
    for name in graphs:
        session = ort_session(out / f"{name}.onnx")
        feeds = {i.name: x.numpy() for i, x in zip(session.get_inputs(), inputs[name], strict=True)}
        got = torch.from_numpy(session.run(None, feeds)[0])
        ref = modules[name](*inputs[name]).float()
        result[name] = {
            "max_abs_err": float((got - ref).abs().max()),
            "max_abs_ref": float(ref.abs().max()),
        }
    return result


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    file = Path(path) / MANIFEST
    if not file.is_file():
        raise FileNotFoundError(
            f"{str(path)!r} is not an ONNX policy export: no {MANIFEST} (written by `robot-dift export-onnx`)"
        )
    return json.loads(file.read_text())
