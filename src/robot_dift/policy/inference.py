"""The fast inference path: cast once, SDPA attention, optional torch.compile / CUDA graphs, and a
per-episode session that embeds every observed frame once.

    policy = prepare_for_inference(load_policy(path), dtype="bf16")   # in place; returns the policy
    session = InferenceSession(policy, generator=torch.Generator().manual_seed(0))
    session.reset()
    for step in range(max_steps):
        session.observe(obs["images"], instruction, obs.get("state"))   # {camera: (h, w, 3) uint8}
        if step % policy.n_action_steps == 0:
            chunk = session.action_chunk()                              # (Ta, Da) raw actions

What each piece buys (docs/facts.md section 6, this CPU): the Student stopped after us8 instead of the
full U-Net (~30%), bf16 weights cast once instead of `torch.autocast` per call (autocast re-casts
every weight on every call on CPU: ~0.6 s per SD2.1 U-Net call), text embeddings cached per
instruction, and observation-history frames embedded once (`InferenceSession`). torch.compile and
channels_last were slower on this CPU, so compile is a flag, off by default.

Precision: the backbone (VAE, Student, text encoders), S2-FPN and readout run in `dtype`; the
observation embedding leaves the readout in fp32, so the action head - its DDIM arithmetic and
the clipping of x0 to [-1, 1] - and the action/state normalisation stay fp32 (the head is <1% of
the cost at batch 1 and bf16 buys it nothing here). The 2D RoPE frequencies stay fp32 (angles of
a 16-wide grid lose ~0.1 rad in bf16).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import torch
from torch import nn

from robot_dift.policy.history import ObservationHistory, collate
from robot_dift.precision import resolve_precision
from robot_dift.readout.rope2d import RoPE2D

DType = Literal["auto", "fp32", "bf16", "fp16"]
DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
_HOOKS_ATTR = "_inference_hooks"


def resolve_dtype(dtype: str, device: torch.device | str, prefer: str = "bf16") -> torch.dtype:
    """ "auto" | "fp32" | "bf16" | "fp16" -> torch dtype; fp16 only on CUDA (CPU fp16 kernels are slow or
    missing). "auto": `prefer` where the device computes it natively, else fp32 (robot_dift.precision)."""
    if dtype not in ("auto", *DTYPES):
        raise ValueError(f"dtype={dtype!r}; allowed: auto, {', '.join(DTYPES)}")
    if dtype == "fp16" and torch.device(device).type != "cuda":
        raise ValueError(f"dtype='fp16' needs a CUDA device (got {str(device)!r}); use 'bf16' on CPU")
    return resolve_precision(dtype, device, prefer=prefer, what="dtype").dtype


def use_sdpa_attention(module: nn.Module) -> nn.Module:
    """Set torch SDPA attention explicitly on every diffusers and transformers model inside `module`."""
    from diffusers.models.attention_processor import AttnProcessor2_0  # lazy: heavy dependency (diffusers)
    from transformers import PreTrainedModel  # lazy: heavy dependency (transformers)

    for m in module.modules():
        if hasattr(m, "set_attn_processor") and hasattr(m, "attn_processors"):  # diffusers AttentionMixin
            if any(not isinstance(p, AttnProcessor2_0) for p in m.attn_processors.values()):
                m.set_attn_processor(AttnProcessor2_0())
        elif isinstance(m, PreTrainedModel) and m.config._attn_implementation != "sdpa":
            m.set_attn_implementation("sdpa")
    return module


def cast_module(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """Cast parameters and floating buffers once; RoPE frequencies stay fp32."""

    module.to(dtype)
    for m in module.modules():
        if isinstance(m, RoPE2D):
            m.inv_freq = m.inv_freq.float()
    return module


def _fp32_output(_module, _inputs, output):
    return output.float()


def _compile_blocks(policy: nn.Module, mode: str) -> None:
    """Compile the policy's blocks in place (`nn.Module.compile`, state-dict keys unchanged); the
    encoder says how it is compiled (`Encoder.compile_for_inference`)."""
    policy.encoder.compile_for_inference(mode)
    policy.fpn.compile(mode=mode)
    policy.readout.compile(mode=mode)
    policy.head.unet.compile(mode=mode)


def prepare_for_inference(
    policy: nn.Module,
    dtype: DType = "auto",
    compile: bool = False,
    cuda_graphs: bool = False,
    device: torch.device | str | None = None,
    prefer: str = "bf16",
) -> nn.Module:
    """Ready a RobotDiftPolicy for deployment, in place (returns it).

    - eval mode, no gradients (frozen by construction: `requires_grad_(False)`);
    - `device`: move it first (None: stay where it is);
    - `dtype`: "auto" (`prefer` where the device computes it natively - CUDA, a CPU with AVX512-BF16 or
      AMX - else fp32) or a dtype: cast the backbone, readout text tower, S2-FPN and readout ONCE (no per-call
      autocast); the head, the action/state normalisation buffers and what the encoder keeps in
      fp32 (`Encoder.keep_fp32`: the Student's learned timestep) stay fp32, and the readout's
      embedding is returned as fp32;
    - torch SDPA attention set explicitly on every diffusers / transformers model;
    - `compile`: torch.compile the blocks (off by default: slower on the project's CPU);
    - `cuda_graphs`: compile with mode="reduce-overhead" (CUDA graphs); CUDA only, needs compile.

    Calling it again re-prepares (e.g. bf16 -> fp32): casts are applied to the current weights, so
    going bf16 -> fp32 does not restore the lost mantissa bits; reload for exact fp32.
    """
    if callable(getattr(policy, "prepare_for_inference", None)):  # a policy kind with its own (the VLA)
        return policy.prepare_for_inference(
            dtype=dtype, compile=compile, cuda_graphs=cuda_graphs, device=device
        )
    if device is not None:
        policy.to(device)
    device = policy.device
    target = resolve_dtype(dtype, device, prefer)
    if cuda_graphs and device.type != "cuda":
        raise ValueError(f"cuda_graphs=True needs the policy on a CUDA device; it is on {str(device)!r}")
    if cuda_graphs and not compile:
        raise ValueError(
            "cuda_graphs=True captures CUDA graphs through torch.compile(mode='reduce-overhead'); pass compile=True"
        )
    policy.eval().requires_grad_(False)
    for handle in getattr(policy, _HOOKS_ATTR, []):
        handle.remove()
    hooks = []
    for name in ("encoder", "readout_text", "fpn", "readout"):
        cast_module(getattr(policy, name), target)
    policy.head.float()
    policy.encoder.keep_fp32()  # e.g. the Student's timestep: 261 is not representable in bf16 (-> 260)
    if target != torch.float32:
        hooks.append(policy.readout.register_forward_hook(_fp32_output))  # embedding -> head in fp32
    setattr(policy, _HOOKS_ATTR, hooks)
    use_sdpa_attention(policy)
    if compile:
        _compile_blocks(policy, "reduce-overhead" if cuda_graphs else "default")
    policy.inference_dtype = dtype
    return policy


# ---------------------------------------------------------------------------------------------
# Planning from episode histories (closed-loop evaluation, serving, one-episode sessions)


def plan_trajectories(
    policy: nn.Module,
    histories: Sequence[ObservationHistory],
    tasks: Sequence[str],
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> torch.Tensor:
    """(B, H, Da) raw actions for B episode histories in one policy call.

    A policy that can plan from histories (`RobotDiftPolicy.plan`: every frame embedded once,
    however many plans it stays in the window for) does; any other `VisuomotorPolicy` gets the
    collated observation batch. `generator`: one per row keeps each episode's sampling noise its
    own, whatever else is in the batch.
    """
    plan = getattr(policy, "plan", None)
    with torch.inference_mode():
        if callable(plan):
            return plan(histories, tasks, generator)
        return policy.predict_trajectory(collate(histories, tasks), generator=generator)


class InferenceSession:
    """One episode of closed-loop control: one `observe` per control step, `plan` when re-planning.

    Keeps the last To observations (`ObservationHistory`); each frame's embedding (backbone +
    S2-FPN + readout) is computed once, when a plan first needs it, and reused by later plans
    (`RobotDiftPolicy.plan`), so `plan(generator)` equals `policy.predict_trajectory` on the
    equivalent To-frame batch with the same generator. At the start of an episode the first frame
    fills the whole history, as Diffusion Policy pads (embedded once).

    Reuse pays when plans are closer together than To steps (re-planning every step, receding
    horizon); with To=2, Ta=8 every plan needs two fresh frames and costs what a stateless
    `predict_trajectory` costs, while frames that no plan reads are never embedded.
    """

    def __init__(self, policy: nn.Module, generator: torch.Generator | None = None):
        self.policy = policy
        self.generator = generator
        self.history = ObservationHistory.for_policy(policy)
        self.backbone_calls = 0  # embedding calls (each a batched pass over the new frames)
        self.frames_embedded = 0  # frames (each V views) through the backbone
        self._task: str | None = None

    @property
    def history_length(self) -> int:
        return len(self.history)

    def reset(self) -> None:
        self.history.reset()
        self._task = None
        self.backbone_calls = self.frames_embedded = 0
        self.policy.reset()

    def observe(self, images: Mapping[str, Any], task: str, state: Any = None) -> None:
        """Add the newest observation: {camera: (h, w, 3) uint8}, the instruction, (Ds,) state if used."""
        if not isinstance(task, str):
            raise TypeError(f"task must be one instruction string; got {type(task).__name__}")
        self.history.append(images, state)
        self._task = task

    @torch.inference_mode()
    def conditioning(self) -> torch.Tensor:
        """(1, G) global conditioning of the current history; embeds only frames not embedded yet."""
        if self._task is None:
            raise RuntimeError("no observation yet: call observe() before plan()")
        emb, new = self.policy.embed_histories([self.history], [self._task])  # (1, To, E)
        if new:
            self.backbone_calls += 1
            self.frames_embedded += new
        return self.policy.conditioning(emb, self.policy.history_state([self.history]))

    @torch.inference_mode()
    def plan(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """(H, Da) raw actions for the current history."""
        cond = self.conditioning()
        normalized = self.policy.head.sample(cond, generator or self.generator)  # (1, H, Da) in [-1, 1]
        return self.policy.unnormalize_actions(normalized)[0]

    def action_chunk(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """(Ta, Da): the executed slice [To-1, To-1+Ta) of `plan`, as predict_action_chunk returns it."""
        start = int(self.policy.n_obs_steps) - 1
        return self.plan(generator)[start : start + int(self.policy.n_action_steps)]
