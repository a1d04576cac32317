"""The Robot-DIFT backbone: frozen VAE -> clean latent z0 -> Student U-Net -> named decoder maps.

Deterministic and single-pass: one VAE encode (posterior mode) and one truncated Student pass per
view, all views batched, the caption's text embedding cached. `save_pretrained` writes the
*deployable* backbone - Student U-Net (+ its learned timestep), VAE, text encoder, tokenizer and
optionally the S2-FPN - in the diffusers folder layout; no Teacher and no projection heads.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from robot_dift.backbone.base import FeatureBackbone
from robot_dift.backbone.latents import LatentEncoder
from robot_dift.backbone.sd import SDComponents, load_sd_components
from robot_dift.backbone.student import StudentUNet
from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.backbone.unet_maps import validate_map_names
from robot_dift.constants import DEFAULT_FPN_MAPS
from robot_dift.io_utils import atomic_dir

BACKBONE_CONFIG = "robot_dift_backbone.json"
BACKBONE_WEIGHTS = "robot_dift_backbone.safetensors"


@dataclass
class RobotDiftBackboneConfig:
    maps: tuple[str, ...] = DEFAULT_FPN_MAPS  # what forward() returns by default (coarse to fine)
    timestep_init: float = 261.0  # Student's learned scalar timestep, initial value
    learn_timestep: bool = True
    text_conditioning: bool = True  # the caption, else the empty prompt
    early_stop: bool = True  # stop the U-Net after the deepest requested map

    def __post_init__(self):
        self.maps = validate_map_names(self.maps)


class RobotDiftBackbone(FeatureBackbone):
    def __init__(
        self,
        components: SDComponents,
        config: RobotDiftBackboneConfig | None = None,
        copy_student: bool = True,
    ):
        super().__init__()
        self.config = config or RobotDiftBackboneConfig()
        self.maps = self.config.maps
        self.latents = LatentEncoder(components.vae)
        self.text = CachedTextEncoder(components.tokenizer, components.text_encoder)
        self.student = StudentUNet(
            components.unet,
            self.config.timestep_init,
            self.config.learn_timestep,
            self.config.early_stop,
            copy_weights=copy_student,
        )
        self.scheduler = components.scheduler  # kept so an exported folder is a complete diffusers layout

    @classmethod
    def from_source(
        cls,
        source: str | os.PathLike,
        config: RobotDiftBackboneConfig | None = None,
        torch_dtype: torch.dtype | None = None,
    ) -> RobotDiftBackbone:
        """A fresh Student (theta <- theta_0) from a hub id or diffusers folder (SD2.1, tiny teacher)."""
        return cls(load_sd_components(source, torch_dtype), config, copy_student=False)

    def map_channels(self) -> dict[str, int]:
        return self.student.map_channels()

    def text_embeddings(self, texts: Sequence[str] | None, n: int) -> torch.Tensor:
        """(n, L, D) U-Net conditioning: the captions (cached), or the empty prompt."""
        if texts is None or not self.config.text_conditioning:
            texts = [""] * n
        if len(texts) != n:
            raise ValueError(f"got {len(texts)} texts for {n} images; give one per image")
        return self.text(list(texts))

    def encode_latents(self, images: torch.Tensor, input_range: str = "0_1") -> torch.Tensor:
        return self.latents(images, input_range)  # (N, c, h, w), no grad: the VAE is frozen

    def forward_latents(
        self,
        z0: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        text_emb: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Student maps s^(k) from clean latents z0 (N, c, h, w) (e.g. from a latent cache)."""
        if text_emb is None:
            text_emb = self.text_embeddings(texts, z0.shape[0])
        return self.student(z0, text_emb.to(z0.device), maps or self.maps)

    def forward(
        self,
        images: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        input_range: str = "0_1",
    ) -> dict[str, torch.Tensor]:
        z0 = self.encode_latents(images, input_range)
        return self.forward_latents(z0, texts, maps)

    # -- deployable export -----------------------------------------------------------------------
    def save_pretrained(
        self, path: str | os.PathLike, fpn: torch.nn.Module | None = None, fpn_config: dict | None = None
    ) -> Path:
        """Write the deployable backbone folder atomically (Student, VAE, text encoder, optional S2-FPN)."""
        path = Path(path)
        with atomic_dir(path) as tmp:
            SDComponents(
                self.student.unet, self.latents.vae, self.text.text_model, self.text.tokenizer, self.scheduler
            ).save_pretrained(tmp)
            tensors = {"student.timestep": self.student.timestep.detach().float().reshape(1).contiguous()}
            if fpn is not None:
                tensors.update({f"s2fpn.{k}": v.detach().contiguous() for k, v in fpn.state_dict().items()})
            save_file(tensors, str(tmp / BACKBONE_WEIGHTS))
            meta = {"kind": "robot_dift", "config": asdict(self.config), "fpn": fpn_config}
            (tmp / BACKBONE_CONFIG).write_text(json.dumps(meta, indent=2))
        return path

    @classmethod
    def from_pretrained(
        cls, path: str | os.PathLike, torch_dtype: torch.dtype | None = None
    ) -> tuple[RobotDiftBackbone, dict | None, dict[str, torch.Tensor]]:
        """Load an exported backbone: (backbone, fpn config or None, fpn state dict (maybe empty))."""
        path = Path(path)
        for name in (BACKBONE_CONFIG, BACKBONE_WEIGHTS):
            if not (path / name).is_file():
                raise FileNotFoundError(
                    f"{str(path)!r} is not an exported Robot-DIFT backbone: missing {name} "
                    "(written by RobotDiftBackbone.save_pretrained / `robot-dift train stage1`)"
                )
        meta = json.loads((path / BACKBONE_CONFIG).read_text())
        config = RobotDiftBackboneConfig(**meta["config"])
        backbone = cls(load_sd_components(path, torch_dtype), config, copy_student=False)
        tensors = load_file(str(path / BACKBONE_WEIGHTS))
        with torch.no_grad():
            backbone.student.timestep.copy_(tensors.pop("student.timestep")[0])
        fpn_state = {k.removeprefix("s2fpn."): v for k, v in tensors.items() if k.startswith("s2fpn.")}
        return backbone, meta.get("fpn"), fpn_state
