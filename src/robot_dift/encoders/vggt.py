"""`vggt`, `fastvggt`: the geometry-grounded controls, as adapters around the authors' own code.

VGGT (Wang et al. 2025, facebookresearch/vggt) and FastVGGT (Shen et al., mystorm16/FastVGGT: VGGT
with training-free token merging in the global attention) are not reimplemented here: the adapter
imports the installed package's `vggt.models.aggregator.Aggregator` - the image-to-token trunk that
VGGT's camera / depth / point heads read - and exposes its per-frame patch tokens as maps.

    images (N, 3, S, S) in [0, 1], S = 518 (VGGT's training size; any multiple of the patch size 14)
    -> (N / L, L, 3, S, S)          L = `sequence_length` consecutive images form one sequence (1: each
                                    image alone; the policy's views of a frame are consecutive)
    aggregated_tokens_list, patch_start_idx = aggregator(images)
    aggregated_tokens_list[k]       (B, L, P, 2C): frame-attention ⊕ global-attention output of block k,
                                    P = 1 camera + 4 register + (S/14)^2 patch tokens
    A<k> = tokens[:, :, patch_start_idx:] as the patch grid   (N, 2C, S/14, S/14)

The aggregator normalises the [0, 1] images itself (ResNet mean/std), so `encode_inputs` only
resizes. Maps `A<k>` are what VGGT's DPT heads read (the concatenated 2C = 2048 channels, prefix
tokens dropped); the default maps are the DPT heads' own layers A4, A11, A17, A23 (shallow to deep,
one resolution), the native readout the last. VGGT returns all 24 blocks; FastVGGT's aggregator
returns only those four. Both are frozen in Stage II and have no Teacher.

Installation (neither is on PyPI; both install the Python module `vggt`, so one at a time):

    vggt      pip install git+https://github.com/facebookresearch/vggt
    fastvggt  git clone https://github.com/mystorm16/FastVGGT && export PYTHONPATH=$PWD/FastVGGT
              (no packaging; its aggregator computes in bf16 with tensors on "cuda": GPU only;
              the adapter casts its weights to bf16 and returns float32 maps)

Without the package, building raises `EncoderUnavailableError` (an ImportError) naming the command.

Sources: a hub id or folder of VGGT weights (`facebook/VGGT-1B`: config.json + model.safetensors;
FastVGGT's README uses `facebook/VGGT_tracker_fixed`'s model_tracker_fixed_e20.pt), a checkpoint
file (.pt / .safetensors), or an export (aggregator.safetensors + aggregator_config.json, written by
`save_pretrained`); None: random weights at `arch` (Aggregator keyword arguments).
"""

from __future__ import annotations

import inspect
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from safetensors.torch import load_file, save_file
from torch import nn

from robot_dift.encoders.base import (
    Encoder,
    EncoderConfig,
    EncoderOutput,
    EncoderUnavailableError,
    check_images_unit,
)
from robot_dift.hub import resolve_source
from robot_dift.io_utils import write_json_atomic

DPT_LAYERS = (4, 11, 17, 23)  # the aggregator blocks VGGT's DPT heads read (FastVGGT: the only ones returned)
AGGREGATOR_WEIGHTS = "aggregator.safetensors"
AGGREGATOR_CONFIG = "aggregator_config.json"
_CHECKPOINT_FILES = ("model.safetensors", "pytorch_model.bin")
# VGGT.__init__(img_size=518, patch_size=14, embed_dim=1024) builds Aggregator(**these), the rest defaults
VGGT_1B_AGGREGATOR = dict(img_size=518, patch_size=14, embed_dim=1024)


@dataclass(frozen=True)
class VGGTFamily:
    display: str
    repo: str
    install: str
    default_source: str
    hub_files: tuple[str, ...]  # what to fetch of a hub repo (the weights come in two formats there)
    fast: bool  # FastVGGT's fork: token merging, returns only the DPT layers


FAMILIES: dict[str, VGGTFamily] = {
    "vggt": VGGTFamily(
        "VGGT",
        "facebookresearch/vggt",
        "pip install git+https://github.com/facebookresearch/vggt",
        "facebook/VGGT-1B",
        ("*.json", "*.safetensors"),
        fast=False,
    ),
    "fastvggt": VGGTFamily(
        "FastVGGT",
        "mystorm16/FastVGGT",
        "git clone https://github.com/mystorm16/FastVGGT && export PYTHONPATH=$PWD/FastVGGT",
        "facebook/VGGT_tracker_fixed",
        ("*.json", "*.pt"),
        fast=True,
    ),
}


@dataclass(frozen=True)
class VGGTConfig(EncoderConfig):
    NAMES = tuple(FAMILIES)

    name: str = "vggt"
    arch: dict[str, Any] | None = None  # Aggregator keyword arguments for random weights (source None)
    sequence_length: int = 1  # consecutive images aggregated as one multi-view sequence
    merging: int | None = None  # fastvggt: first block whose global attention merges tokens (None: off)

    def __post_init__(self):
        super().__post_init__()
        if self.sequence_length < 1:
            raise ValueError(f"sequence_length={self.sequence_length} must be >= 1")
        if self.merging is not None and self.name != "fastvggt":
            raise ValueError(f"merging={self.merging} is FastVGGT's option; {self.name} has no token merging")
        if self.merging is not None and self.sequence_length < 2:
            # FastVGGT keeps the first frame's tokens as merge targets: a single frame has nothing to merge
            raise ValueError(
                f"merging={self.merging} needs sequences of >= 2 images (FastVGGT merges the other frames' "
                f"tokens); set sequence_length (e.g. the number of camera views) or merging=None"
            )
        if self.maps is not None:
            bad = [m for m in self.maps if not re.fullmatch(r"A\d+", m)]
            if bad:
                raise ValueError(f"{self.name} maps are aggregator layers A<k>; got {bad}")

    @property
    def family(self) -> VGGTFamily:
        return FAMILIES[self.name]


def import_aggregator(name: str) -> type[nn.Module]:
    """The installed package's Aggregator class, checked to be the fork `name` needs."""
    family = FAMILIES[name]
    try:
        from vggt.models.aggregator import Aggregator  # lazy: optional dependency (vggt)
    except ImportError as err:
        raise EncoderUnavailableError(
            f"encoder {name!r} needs {family.display} ({family.repo}; not on PyPI), which is not installed "
            f"({err}). Install it: {family.install}"
        ) from None
    fast = "merging" in inspect.signature(Aggregator.__init__).parameters
    if fast != family.fast:
        other = FAMILIES["fastvggt" if fast else "vggt"]
        raise EncoderUnavailableError(
            f"encoder {name!r} needs {family.display} ({family.repo}), but the installed `vggt` module is "
            f"{other.display}'s ({other.repo}); both are named `vggt`, install one at a time: {family.install}"
        )
    return Aggregator


def read_vggt_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(the aggregator's state dict, VGGT's init fields from config.json) of a weights file or folder."""
    init: dict[str, Any] = {}
    if path.is_dir():
        if (path / "config.json").is_file():
            init = json.loads((path / "config.json").read_text())
        found = [path / n for n in _CHECKPOINT_FILES if (path / n).is_file()] + sorted(path.glob("*.pt"))
        if not found:
            raise FileNotFoundError(
                f"VGGT weights folder {str(path)!r} has no weights ({', '.join(_CHECKPOINT_FILES)} or a *.pt); "
                "download them with `hf download facebook/VGGT-1B` or pass the checkpoint file"
            )
        path = found[0]
    if path.suffix == ".safetensors":
        state = load_file(str(path))
    else:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]  # a training checkpoint
    agg = {k[len("aggregator.") :]: v for k, v in state.items() if k.startswith("aggregator.")}
    if not agg:
        raise ValueError(f"{str(path)!r} holds no aggregator.* weights: not a VGGT checkpoint")
    return agg, init


class VGGTEncoder(Encoder):
    def __init__(
        self,
        aggregator: nn.Module,
        aggregator_kwargs: dict[str, Any],
        config: VGGTConfig,
        output_dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        self.config, self.family = config, config.family
        self.output_dtype = output_dtype  # the maps' dtype, whatever the aggregator computes in
        self.aggregator = aggregator.eval().requires_grad_(False)
        self.aggregator_kwargs = dict(aggregator_kwargs)
        self.patch_size = int(aggregator.patch_size)
        self.depth = int(getattr(aggregator, "depth", len(getattr(aggregator, "frame_blocks", ()))))
        self.channels = 2 * int(aggregator.camera_token.shape[-1])  # frame ⊕ global tokens
        self.input_size = int(config.input_size or aggregator_kwargs.get("img_size", 518))
        if self.input_size < self.patch_size or self.input_size % self.patch_size:
            raise ValueError(
                f"input_size={self.input_size} must be a positive multiple of the patch size {self.patch_size}"
            )
        # which blocks the aggregator's output list holds, in order
        self.layers = (
            tuple(k for k in DPT_LAYERS if k < self.depth) if self.family.fast else tuple(range(self.depth))
        )
        if not self.layers:
            raise ValueError(f"{config.name}: an aggregator of depth {self.depth} returns no layers")
        taps = [k for k in DPT_LAYERS if k in self.layers] or [self.layers[-1]]
        self.default_maps = tuple(f"A{k}" for k in taps)
        self.native_map = self.default_maps[-1]
        g = self.grid_size
        for module in aggregator.modules():  # FastVGGT's merging attention needs the patch grid
            if hasattr(module, "patch_width") and hasattr(module, "patch_height"):
                module.patch_width, module.patch_height = g, g

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def build(cls, config: VGGTConfig, torch_dtype: torch.dtype | None = None) -> VGGTEncoder:
        Aggregator = import_aggregator(config.name)
        extra = {"merging": config.merging} if config.family.fast else {}
        if config.source is None:  # random weights at `arch`
            kwargs = {**VGGT_1B_AGGREGATOR, **(config.arch or {})}
            if config.input_size is not None:
                kwargs["img_size"] = int(config.input_size)
            aggregator, state = Aggregator(**kwargs, **extra), None
        else:
            path = resolve_source(
                config.source, f"{config.name} weights", allow_patterns=list(config.family.hub_files)
            )
            if (path / AGGREGATOR_WEIGHTS).is_file():  # an export
                kwargs = json.loads((path / AGGREGATOR_CONFIG).read_text())
                state = load_file(str(path / AGGREGATOR_WEIGHTS))
            else:  # VGGT's own weights: VGGT(img_size, patch_size, embed_dim).aggregator
                state, init = read_vggt_checkpoint(path)
                kwargs = {k: init.get(k, v) for k, v in VGGT_1B_AGGREGATOR.items()}
            aggregator = Aggregator(**kwargs, **extra)
        if state is not None:
            try:
                missing, unexpected = aggregator.load_state_dict(state, strict=False)
                problem = f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}"
            except RuntimeError as err:  # shape mismatches
                missing, problem = True, str(err).splitlines()[-1].strip()[:300]
            if missing or unexpected:
                raise ValueError(
                    f"{config.source}: the weights do not fit {config.family.display}'s aggregator "
                    f"{kwargs} ({problem})"
                )
        # FastVGGT's aggregator casts its tokens to bf16 itself, so its weights must be bf16 too
        compute_dtype = torch.bfloat16 if config.family.fast else torch_dtype
        if compute_dtype is not None:
            aggregator = aggregator.to(compute_dtype)
        return cls(aggregator, kwargs, config, torch_dtype or torch.float32)

    def save_weights(self, path: Path) -> None:
        state = {k: v.detach().contiguous() for k, v in self.aggregator.state_dict().items()}
        save_file(state, str(path / AGGREGATOR_WEIGHTS))
        write_json_atomic(path / AGGREGATOR_CONFIG, self.aggregator_kwargs)

    # -- interface -------------------------------------------------------------------------------
    @property
    def grid_size(self) -> int:
        return self.input_size // self.patch_size

    @property
    def maps_cacheable(self) -> bool:
        return super().maps_cacheable and self.config.sequence_length == 1  # else maps depend on neighbours

    def map_channels(self) -> dict[str, int]:
        return {f"A{k}": self.channels for k in self.layers}

    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """[0, 1] (N, 3, H, W) -> [0, 1] (N, 3, S, S) (the aggregator normalises them itself)."""
        check_images_unit(images)
        x = images.float()
        if x.shape[-2:] != (self.input_size, self.input_size):
            x = F.interpolate(
                x, size=(self.input_size,) * 2, mode="bilinear", antialias=True, align_corners=False
            ).clamp_(0, 1)
        return x.to(self.aggregator.camera_token.dtype)

    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput:
        """[0, 1] images (N, 3, S, S) -> {A<k>: (N, 2C, S/p, S/p)}; texts ignored."""
        maps = self.check_maps(maps or self.maps)
        n, length = inputs.shape[0], self.config.sequence_length
        if n % length:
            raise ValueError(f"{n} images do not split into sequences of sequence_length={length}")
        images = rearrange(inputs, "(b l) c h w -> b l c h w", l=length)  # (B, L, 3, S, S)
        with torch.no_grad():
            tokens, start = self.aggregator(images)  # [(B, L, P, 2C)], index of the first patch token
        if len(tokens) != len(self.layers):
            raise RuntimeError(
                f"the installed {self.family.display} aggregator returned {len(tokens)} layers; expected "
                f"{len(self.layers)} (blocks {self.layers[0]}..{self.layers[-1]})"
            )
        g, dtype = self.grid_size, self.output_dtype
        out = {}
        for name in maps:
            layer = tokens[self.layers.index(int(name[1:]))][:, :, start:]  # (B, L, g g, 2C), prefix dropped
            out[name] = rearrange(layer, "b l (h w) c -> (b l) c h w", h=g, w=g).to(dtype)
        return EncoderOutput(out, inputs=inputs)
