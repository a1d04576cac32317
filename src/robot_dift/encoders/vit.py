"""Vision transformers of the controlled swaps: `dinov2`, `dinov3`, `clip`, `siglip`, `siglip2`, `robot-dino`.

transformers models, SDPA attention, no torchvision. Images in [0, 1] are resized to `input_size`
(bilinear, antialiased: the whole frame, no centre crop - a robot camera's border matters) and
normalised with the checkpoint's image-processor mean/std (`preprocessor_config.json`), else the
family's published values. Maps are patch-token grids (N, C, h, w), prefix tokens (CLS, registers)
dropped:

    L<i>   the output of transformer block i (0-based, as DPT / Depth Anything index them); for the
           DINO families after the final LayerNorm (as transformers' Dinov2Backbone returns them)
    last   CLIP / SigLIP: the model's last_hidden_state (SigLIP after its post-LayerNorm; CLIP's
           post-LayerNorm only feeds the pooled CLS token, so not applied)

Defaults: DINO families read L2/L5/L8/L11 of a 12-block model (paper Table 2b; scaled to other
depths), their native readout the last block; CLIP and SigLIP read `last`. `robot-dino` is
DINOv2 adapted in Stage I by the same Manifold Distillation recipe as Robot-DIFT, against a frozen
copy of itself on the clean input (no noise, tau unused; `distill.clean.CleanAlignment`).

`source=None` builds the architecture (`arch`, default the paper's B-size) with random weights:
costs do not depend on weights, and tests use tiny configs.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from transformers import (
    CLIPVisionConfig,
    CLIPVisionModel,
    Dinov2Config,
    Dinov2Model,
    DINOv3ViTConfig,
    DINOv3ViTModel,
    PretrainedConfig,
    PreTrainedModel,
    SiglipVisionConfig,
    SiglipVisionModel,
)
from transformers.image_utils import (
    IMAGENET_DEFAULT_MEAN,
    IMAGENET_DEFAULT_STD,
    OPENAI_CLIP_MEAN,
    OPENAI_CLIP_STD,
)

from robot_dift.distill.clean import CleanAlignment
from robot_dift.encoders.base import Encoder, EncoderConfig, EncoderOutput, check_images_unit
from robot_dift.hub import resolve_source
from robot_dift.io_utils import write_json_atomic

B16 = dict(
    hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072, patch_size=16
)
_HF_WEIGHTS = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin")


@dataclass(frozen=True)
class ViTFamily:
    model_class: type[PreTrainedModel]
    config_class: type[PretrainedConfig]
    default_source: str
    mean: tuple[float, ...]
    std: tuple[float, ...]
    paper_arch: dict[str, Any]
    layer_norm: str | None  # attribute of the final norm applied to every L<i> (DINO), or None
    has_last: bool  # exposes "last" (CLIP / SigLIP)
    extra_config: dict[str, Any] = field(default_factory=dict)

    def prefix_tokens(self, config: PretrainedConfig) -> int:
        if self.model_class is SiglipVisionModel:
            return 0
        return 1 + int(getattr(config, "num_register_tokens", 0) or 0)  # CLS (+ registers)


DINOV2 = ViTFamily(
    Dinov2Model,
    Dinov2Config,
    "facebook/dinov2-base",
    IMAGENET_DEFAULT_MEAN,
    IMAGENET_DEFAULT_STD,
    {**B16, "patch_size": 14},
    "layernorm",
    False,
)
FAMILIES: dict[str, ViTFamily] = {
    "dinov2": DINOV2,
    "robot-dino": DINOV2,
    "dinov3": ViTFamily(
        DINOv3ViTModel,
        DINOv3ViTConfig,
        "facebook/dinov3-vitb16-pretrain-lvd1689m",
        IMAGENET_DEFAULT_MEAN,
        IMAGENET_DEFAULT_STD,
        {**B16, "num_register_tokens": 4},
        "norm",
        False,
    ),
    "clip": ViTFamily(
        CLIPVisionModel,
        CLIPVisionConfig,
        "openai/clip-vit-base-patch16",
        OPENAI_CLIP_MEAN,
        OPENAI_CLIP_STD,
        B16,
        None,
        True,
    ),
    "siglip": ViTFamily(
        SiglipVisionModel,
        SiglipVisionConfig,
        "google/siglip-base-patch16-224",
        (0.5, 0.5, 0.5),
        (0.5, 0.5, 0.5),
        B16,
        None,
        True,
        {"vision_use_head": False},  # the attention-pooling head pools to one vector; unused for maps
    ),
    # the fixed-resolution SigLIP 2 checkpoints share SigLIP's vision architecture (transformers
    # loads them with the Siglip classes); the NaFlex variants are not supported here
    "siglip2": ViTFamily(
        SiglipVisionModel,
        SiglipVisionConfig,
        "google/siglip2-base-patch16-224",
        (0.5, 0.5, 0.5),
        (0.5, 0.5, 0.5),
        B16,
        None,
        True,
        {"vision_use_head": False},
    ),
}


@dataclass(frozen=True)
class ViTConfig(EncoderConfig):
    NAMES = tuple(FAMILIES)

    name: str = "dinov2"
    arch: dict[str, Any] | None = None  # transformers config fields for random weights (source None)
    mean: tuple[float, ...] | None = None  # None: the checkpoint's processor, else the family's
    std: tuple[float, ...] | None = None

    def __post_init__(self):
        super().__post_init__()
        for key in ("mean", "std"):
            value = getattr(self, key)
            if value is not None:
                object.__setattr__(self, key, tuple(float(v) for v in value))
                if len(getattr(self, key)) != 3:
                    raise ValueError(f"{key}={value} must hold 3 values")
        if self.std is not None and min(self.std) <= 0:
            raise ValueError(f"std={self.std} must be > 0")

    @property
    def family(self) -> ViTFamily:
        return FAMILIES[self.name]


def _processor_mean_std(path: Path) -> tuple[tuple | None, tuple | None]:
    file = path / "preprocessor_config.json"
    if not file.is_file():
        return None, None

    data = json.loads(file.read_text())
    return data.get("image_mean"), data.get("image_std")


def _check_hf_folder(path: Path, what: str) -> None:
    missing = []
    if not (path / "config.json").is_file():
        missing.append("config.json")
    if not any((path / w).is_file() for w in _HF_WEIGHTS):
        missing.append(f"weights (one of {', '.join(_HF_WEIGHTS)})")
    if missing:
        raise FileNotFoundError(
            f"{what} folder {str(path)!r} is incomplete; missing: {', '.join(missing)} "
            "(a folder written by save_pretrained or downloaded with `hf download`)"
        )


class ViTEncoder(Encoder):
    def __init__(
        self, model: PreTrainedModel, config: ViTConfig, mean: Sequence[float], std: Sequence[float]
    ):
        super().__init__()
        family = config.family
        self.config, self.family = config, family
        self.model = model.eval()
        self.patch_size = int(model.config.patch_size)
        self.input_size = int(config.input_size or 224)
        if self.input_size < self.patch_size or self.input_size % self.patch_size:
            raise ValueError(
                f"input_size={self.input_size} must be a positive multiple of the patch size {self.patch_size}"
            )
        self.depth = int(model.config.num_hidden_layers)
        self.prefix = family.prefix_tokens(model.config)
        self.register_buffer(
            "mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        if family.has_last:
            self.default_maps = ("last",)
        else:  # L2/L5/L8/L11 of 12 blocks, at the same relative depths for other depths
            self.default_maps = tuple(f"L{round(i * (self.depth - 1) / 11)}" for i in (2, 5, 8, 11))
        self.native_map = "last" if family.has_last else f"L{self.depth - 1}"

    # -- construction ------------------------------------------------------------------------------
    @classmethod
    def build(cls, config: ViTConfig, torch_dtype: torch.dtype | None = None) -> ViTEncoder:
        family = config.family
        size = int(config.input_size or 224)
        if config.source is None:  # the architecture with random weights
            arch = {**family.paper_arch, **family.extra_config, **(config.arch or {}), "image_size": size}
            model = family.model_class._from_config(
                family.config_class(**arch), dtype=torch_dtype, attn_implementation="sdpa"
            )
            mean, std = family.mean, family.std
        else:
            path = resolve_source(config.source, f"{config.name} weights")
            _check_hf_folder(path, config.name)
            model = family.model_class.from_pretrained(
                str(path), dtype=torch_dtype, attn_implementation="sdpa", **family.extra_config
            )
            mean, std = _processor_mean_std(path)
            mean, std = mean or family.mean, std or family.std
        return cls(model, config, config.mean or mean, config.std or std)

    # -- interface ---------------------------------------------------------------------------------
    def map_channels(self) -> dict[str, int]:
        c = int(self.model.config.hidden_size)
        names = [f"L{i}" for i in range(self.depth)] + (["last"] if self.family.has_last else [])
        return {n: c for n in names}

    @property
    def grid_size(self) -> int:
        return self.input_size // self.patch_size

    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """[0, 1] (N, 3, H, W) -> normalised (N, 3, S, S) in the model's dtype."""
        check_images_unit(images)
        x = images.float()
        if x.shape[-2:] != (self.input_size, self.input_size):
            x = F.interpolate(
                x, size=(self.input_size,) * 2, mode="bilinear", antialias=True, align_corners=False
            )
        return ((x - self.mean) / self.std).to(self.model.dtype)  # (N, 3, S, S)

    def _grid(self, tokens: torch.Tensor) -> torch.Tensor:
        g = self.grid_size
        return rearrange(tokens[:, self.prefix :], "n (h w) c -> n c h w", h=g, w=g)  # (N, C, g, g)

    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput:
        """Normalised pixels -> {L<i> / last: (N, C, S/p, S/p)}; texts ignored (not language-conditioned)."""
        maps = self.check_maps(maps or self.maps)
        kwargs: dict[str, Any] = {"output_hidden_states": any(m != "last" for m in maps)}
        if self.family.model_class is not DINOv3ViTModel:  # DINOv3's RoPE takes any grid
            kwargs["interpolate_pos_encoding"] = self.input_size != int(self.model.config.image_size)
        out = self.model(pixel_values=inputs, **kwargs)
        norm = getattr(self.model, self.family.layer_norm) if self.family.layer_norm else None
        result = {}
        for name in maps:
            if name == "last":
                tokens = out.last_hidden_state
            else:
                tokens = out.hidden_states[int(name[1:]) + 1]  # [0] is the patch embedding
                tokens = norm(tokens) if norm is not None else tokens
            result[name] = self._grid(tokens)
        return EncoderOutput(result, inputs=inputs)

    def save_weights(self, path: Path) -> None:
        self.model.save_pretrained(path)
        write_json_atomic(
            path / "preprocessor_config.json",
            {
                "image_mean": self.mean.flatten().tolist(),
                "image_std": self.std.flatten().tolist(),
                "size": {"height": self.input_size, "width": self.input_size},
            },
        )

    def make_distiller(self, config):
        """Robot-DINO's Stage I: align to a frozen copy of this model on the clean input."""
        if self.config.name != "robot-dino":
            return None
        return CleanAlignment.from_student(self, config)
