"""Vision towers of the VLA: images in [0, 1] (+ instructions) -> patch tokens (N, T, C).

    DinoSigLIPTower   OpenVLA's `dinosiglip-vit-so-224px`: DINOv2 ViT-L/14 with 4 registers and
                      SigLIP SO400M/14, both at 224 px; each gives the patch tokens of its
                      second-to-last block (no final norm, prefix tokens dropped, as Prismatic's
                      `get_intermediate_layers(n={depth - 2})`), concatenated by channel:
                      1024 + 1152 = 2176 channels x 256 tokens. transformers' Dinov2WithRegisters /
                      SiglipVision models; OpenVLA's timm-named weights load through vla.checkpoint.
    RegistryTower     any registry encoders (robot_dift.encoders), frozen: each part's map (or its
                      Stage I export's S2-FPN output, "s2fpn") flattened row-major to h*w tokens,
                      optionally average-pooled to grid x grid first; parts concatenated by channel.

DIFT-VLA's tower: the Robot-DIFT Student (Stage I export) + its S2-FPN over us3/us6/us8. At
256 px the S2-FPN map is 256 x 16 x 16 (us8's grid), i.e. 256 tokens of width 256 - OpenVLA's
token count; at the tiny preset's 64 px it is 8 x 8 = 64 tokens (docs/vla.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from robot_dift.encoders import build_encoder
from robot_dift.encoders.base import read_encoder_json
from robot_dift.hub import resolve_source
from robot_dift.vla.config import DINO_L14_REG, S2FPN_MAP, SIGLIP_SO400M_14, TowerConfig

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)  # DINOv2 (timm data_cfg)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


class NoPatchTokensError(ValueError):
    """A tower part yields no (N, C, h, w) grid to flatten into patch tokens."""


def to_tokens(x: torch.Tensor, where: str, grid: int | None = None) -> torch.Tensor:
    """(N, C, h, w) map -> (N, h*w, C) tokens (row-major), average-pooled to grid x grid first."""
    if x.ndim != 4 or x.shape[-1] * x.shape[-2] < 1:
        raise NoPatchTokensError(
            f"{where} gives no patch tokens: expected a (N, C, h, w) map, got shape {tuple(x.shape)}"
        )
    if grid is not None and tuple(x.shape[-2:]) != (grid, grid):
        x = F.adaptive_avg_pool2d(x, grid)
    return rearrange(x, "n c h w -> n (h w) c")


def _resize(images: torch.Tensor, size: int) -> torch.Tensor:
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="bilinear", antialias=True, align_corners=False)


def _normalise(x: torch.Tensor, mean, std) -> torch.Tensor:
    m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s


class DinoSigLIPTower(nn.Module):
    """OpenVLA's fused tower. `dino` / `siglip` are transformers models (names in vla.checkpoint)."""

    kind = "dinosiglip"

    def __init__(self, config: TowerConfig):
        super().__init__()
        # lazy: heavy dependency (transformers)
        from transformers import (
            Dinov2WithRegistersConfig,
            Dinov2WithRegistersModel,
            SiglipVisionConfig,
            SiglipVisionModel,
        )

        self.config, size = config, config.image_size
        if config.dino_source:
            path = resolve_source(config.dino_source, "DINOv2-with-registers weights")
            self.dino = Dinov2WithRegistersModel.from_pretrained(str(path), attn_implementation="sdpa")
        else:
            arch = {**DINO_L14_REG, **(config.dino_arch or {}), "image_size": size}
            self.dino = Dinov2WithRegistersModel._from_config(
                Dinov2WithRegistersConfig(**arch), attn_implementation="sdpa"
            )
        if config.siglip_source:
            path = resolve_source(config.siglip_source, "SigLIP weights")
            self.siglip = SiglipVisionModel.from_pretrained(str(path), attn_implementation="sdpa")
        else:
            arch = {**SIGLIP_SO400M_14, **(config.siglip_arch or {}), "image_size": size}
            self.siglip = SiglipVisionModel._from_config(
                SiglipVisionConfig(**arch), attn_implementation="sdpa"
            )
        grids = {}
        for name, model in (("dino", self.dino), ("siglip", self.siglip)):
            patch = int(model.config.patch_size)
            if size % patch:
                raise ValueError(f"tower image_size={size} is not a multiple of {name}'s patch size {patch}")
            grids[name] = size // patch
        if grids["dino"] != grids["siglip"]:
            raise ValueError(f"DINO and SigLIP give different token grids at {size} px: {grids}")
        self.n_tokens = grids["dino"] ** 2
        self.width = int(self.dino.config.hidden_size) + int(self.siglip.config.hidden_size)
        self.prefix = 1 + int(self.dino.config.num_register_tokens)  # CLS + registers

    def forward(
        self, images: torch.Tensor, texts: Sequence[str] | None = None, generator=None
    ) -> torch.Tensor:
        """(N, 3, h, w) in [0, 1] -> (N, T, 2176) patch tokens (texts unused)."""
        x = _resize(images.float(), self.config.image_size)
        dtype = self.dino.dtype
        dino = self.dino(
            pixel_values=_normalise(x, IMAGENET_MEAN, IMAGENET_STD).to(dtype), output_hidden_states=True
        )
        sig = self.siglip(
            pixel_values=_normalise(x, SIGLIP_MEAN, SIGLIP_STD).to(dtype), output_hidden_states=True
        )
        a = dino.hidden_states[-2][:, self.prefix :]  # (N, T, 1024): block depth-2, patches only
        b = sig.hidden_states[-2]  # (N, T, 1152): SigLIP has no prefix tokens
        return torch.cat([a, b], dim=-1)


class RegistryTower(nn.Module):
    """Frozen registry encoders' maps as patch tokens (DIFT-VLA: Robot-DIFT + its S2-FPN)."""

    kind = "registry"

    def __init__(self, config: TowerConfig):
        super().__init__()
        # lazy: keeps the VLA's config layer free of the readout stack
        from safetensors.torch import load_file

        from robot_dift.readout.s2fpn import S2FPN, FPNConfig

        self.config = config
        self.encoders, self.fpns = nn.ModuleList(), nn.ModuleList()
        self.read: list[tuple[str, ...]] = []
        widths = []
        for i, part in enumerate(config.parts):
            enc = build_encoder(part.encoder).freeze()
            channels = enc.map_channels()
            where = f"tower part {i} ({part.encoder.name})"
            if part.map == S2FPN_MAP:
                source = part.encoder.source
                record = read_encoder_json(source) if source and Path(source).is_dir() else None
                file = Path(source or ".") / "fpn.safetensors"
                if record is None or not record.get("fpn") or not file.is_file():
                    raise NoPatchTokensError(
                        f"{where}: map 's2fpn' reads a Stage I export's S2-FPN, but {source!r} carries none "
                        f"(encoder.json 'fpn' + fpn.safetensors); give one of its maps: {', '.join(channels)}"
                    )
                fpn = S2FPN(FPNConfig.from_dict(record["fpn"]), channels)
                fpn.load_state_dict(load_file(str(file)))
                fpn.requires_grad_(False).eval()
                self.fpns.append(fpn)
                self.read.append(tuple(fpn.config.maps))
                widths.append(int(fpn.out_channels))
            else:
                if part.map not in channels:
                    raise NoPatchTokensError(
                        f"{where} has no map {part.map!r} to take patch tokens from; it gives "
                        f"{', '.join(channels)} (or 's2fpn' for a Stage I export)"
                    )
                self.fpns.append(nn.Identity())
                self.read.append((part.map,))
                widths.append(int(channels[part.map]))
            self.encoders.append(enc)
        self.width = sum(widths)

    def train(self, mode: bool = True):
        return super().train(False)  # frozen by construction

    @torch.no_grad()
    def forward(
        self,
        images: torch.Tensor,
        texts: Sequence[str] | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(N, 3, h, w) in [0, 1] and N instructions -> (N, T, sum C) patch tokens."""
        tokens = []
        for i, (enc, fpn, maps) in enumerate(zip(self.encoders, self.fpns, self.read, strict=True)):
            x = enc.encode_inputs(_resize(images.float(), enc.input_size))
            noise = None
            if enc.stochastic:
                shape = enc.noise_shape(x)
                noise = torch.randn(
                    shape, generator=generator, device="cpu" if generator is None else generator.device
                ).to(x)
            out = enc.forward_inputs(x, list(texts) if texts is not None else None, maps, noise).maps
            m = out[maps[0]] if isinstance(fpn, nn.Identity) else fpn(out)
            tokens.append(to_tokens(m.float(), f"tower part {i} ({enc.config.name})", self.config.grid))
        counts = {t.shape[1] for t in tokens}
        if len(counts) != 1:
            raise ValueError(
                f"tower parts give different token counts {[t.shape[1] for t in tokens]}; set tower.grid "
                f"to pool them to one grid"
            )
        return torch.cat(tokens, dim=-1)


def build_tower(config: TowerConfig) -> nn.Module:
    return DinoSigLIPTower(config) if config.kind == "dinosiglip" else RegistryTower(config)
