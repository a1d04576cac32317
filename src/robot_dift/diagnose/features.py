"""What every diagnostic reads: a `FeatureSource` turns rendered frames (+ instructions) into named maps.

    source = load_source("pixels")                    # or "random", "policy:PATH", "backbone:PATH"
    maps = source(images, texts)                      # images (N, H, W, 3) uint8, texts: N strings
    maps["rgb"]                                       # (N, C, h, w) float32 on the CPU, one per raw map
    maps.get("fused")                                 # (N, C, h, w) the S2-FPN output, when the source has one

A map covers the whole image (h x w cells over H x W pixels, the `metrics` pixel convention), so
any map can be compared with the simulator's ground-truth pixels. Optional capabilities, each
declared by a flag so that a kind skips a source *with a note* instead of silently:

    has_attention  -> attention(images, texts): (N, h, w) language-readout attention (sums to 1)
    action_cameras -> actions(views, texts, states, seed): (N, H, Da) predicted action trajectory

Adding a source: subclass `FeatureSource`, implement `_features(x, texts)` (x float (n, 3, H, W) in
[0, 1]), and register a builder in `SOURCE_BUILDERS` (spec prefix -> builder(argument, name)).
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

FUSED = "fused"


def check_images(images: np.ndarray, texts: Sequence[str]) -> None:
    if (
        not isinstance(images, np.ndarray)
        or images.dtype != np.uint8
        or images.ndim != 4
        or images.shape[-1] != 3
    ):
        raise ValueError(
            f"images must be a uint8 numpy array (N, H, W, 3); got {type(images).__name__} "
            f"{getattr(images, 'dtype', None)} {getattr(images, 'shape', None)}"
        )
    if isinstance(texts, str) or len(texts) != len(images):
        raise ValueError(f"give one instruction per image: {len(images)} images, texts={texts!r}")


def to_float(images: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float32 (N, 3, H, W) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


class FeatureSource(ABC):
    """Frames -> named feature maps. Subclasses set `name`, `maps`, `has_fused` and implement `_features`."""

    name: str
    maps: tuple[str, ...]  # raw map names, coarse to fine
    has_fused: bool = False  # __call__ also returns FUSED (the S2-FPN output)
    has_attention: bool = False
    action_cameras: tuple[str, ...] = ()  # cameras `actions` needs, in order; () = no actions
    batch_size: int = 8

    @property
    def primary(self) -> str:
        """The map a policy would read: the fused map when there is one, else the finest raw map."""
        return FUSED if self.has_fused else self.maps[-1]

    @property
    def all_maps(self) -> tuple[str, ...]:
        return (*self.maps, FUSED) if self.has_fused else tuple(self.maps)

    @abstractmethod
    def _features(self, x: torch.Tensor, texts: list[str]) -> dict[str, torch.Tensor]:
        """x float (n, 3, H, W) in [0, 1] -> {map: (n, C, h, w)} (+ FUSED)."""

    @torch.no_grad()
    def __call__(self, images: np.ndarray, texts: Sequence[str]) -> dict[str, torch.Tensor]:
        check_images(images, texts)
        out: dict[str, list[torch.Tensor]] = {}
        for i in range(0, len(images), self.batch_size):
            feats = self._features(
                to_float(images[i : i + self.batch_size]), list(texts[i : i + self.batch_size])
            )
            for k, v in feats.items():
                out.setdefault(k, []).append(v.detach().float().cpu())
        missing = [m for m in self.all_maps if m not in out]
        if missing:
            raise RuntimeError(f"source {self.name!r} did not return the maps {missing}")
        return {k: torch.cat(v) for k, v in out.items() if k in self.all_maps}

    def attention(self, images: np.ndarray, texts: Sequence[str]) -> torch.Tensor:
        raise NotImplementedError(f"source {self.name!r} has no language-readout attention")

    def actions(
        self,
        views: Mapping[str, np.ndarray],
        texts: Sequence[str],
        states: np.ndarray | None = None,
        seed: int = 0,
    ) -> torch.Tensor:
        raise NotImplementedError(f"source {self.name!r} predicts no actions")

    def describe(self) -> dict:
        return {
            "class": type(self).__name__,
            "maps": list(self.maps),
            "fused": self.has_fused,
            "attention": self.has_attention,
            "actions": bool(self.action_cameras),
        }


# ---------------------------------------------------------------------------- reference sources


class PixelSource(FeatureSource):
    """Raw pixels as features: the image ("rgb"), an 8x area-downsampled copy ("rgb_s8") and each
    pixel's 5x5 neighbourhood ("patch5", 75 channels: classic patch matching, the primary map).

    Each image's mean colour is subtracted, so cosine similarity compares colour contrast rather
    than saying "every pixel is bright" (raw [0, 1] RGB vectors all point into one octant). A
    single RGB vector is ambiguous wherever colours repeat; the patch is the fair pixel baseline.
    """

    maps = ("rgb_s8", "rgb", "patch5")

    def __init__(self, name: str = "pixels", stride: int = 8, patch: int = 5):
        self.name, self.stride, self.patch = name, stride, patch
        self.maps = ("rgb_s8", "rgb", f"patch{patch}")

    def _features(self, x: torch.Tensor, texts: list[str]) -> dict[str, torch.Tensor]:
        x = x - x.mean(dim=(2, 3), keepdim=True)  # (n, 3, H, W)
        n, _, h, w = x.shape
        small = F.interpolate(x, size=(max(1, h // self.stride), max(1, w // self.stride)), mode="area")
        k = self.patch
        padded = F.pad(x, (k // 2,) * 4, mode="replicate")
        patches = F.unfold(padded, k).reshape(n, 3 * k * k, h, w)  # (n, 3 k^2, H, W)
        return {"rgb": x, "rgb_s8": small, f"patch{k}": patches}

    def describe(self) -> dict:
        return {
            **super().describe(),
            "stride": self.stride,
            "patch": self.patch,
            "centred": "per-image mean colour subtracted",
        }


class RandomConvNet(nn.Module):
    """A frozen, randomly initialised conv net (3 stages at strides 2, 4, 8) and a random S2-FPN."""

    def __init__(self, seed: int = 0, widths: tuple[int, int, int] = (32, 64, 64), fpn_width: int = 32):
        super().__init__()
        from robot_dift.readout.s2fpn import S2FPN, FPNConfig

        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)  # all init draws below come from this seed
        try:
            c1, c2, c3 = widths
            self.stages = nn.ModuleList(
                [
                    nn.Sequential(
                        nn.Conv2d(3, c1, 3, 2, 1), nn.ReLU(), nn.Conv2d(c1, c1, 3, 1, 1), nn.ReLU()
                    ),
                    nn.Sequential(
                        nn.Conv2d(c1, c2, 3, 2, 1), nn.ReLU(), nn.Conv2d(c2, c2, 3, 1, 1), nn.ReLU()
                    ),
                    nn.Sequential(
                        nn.Conv2d(c2, c3, 3, 2, 1), nn.ReLU(), nn.Conv2d(c3, c3, 3, 1, 1), nn.ReLU()
                    ),
                ]
            )
            self.fpn = S2FPN(
                FPNConfig(maps=("c3", "c2", "c1"), width=fpn_width, groups=8), dict(c1=c1, c2=c2, c3=c3)
            )
        finally:
            torch.random.set_rng_state(gen_state)
        self.requires_grad_(False).eval()

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        h = (x - 0.5) / 0.25  # (n, 3, H, W)
        out = {}
        for i, stage in enumerate(self.stages, start=1):
            h = stage(h)
            out[f"c{i}"] = h  # (n, C_i, H / 2^i, W / 2^i)
        out[FUSED] = self.fpn(out)
        return out


class RandomSource(FeatureSource):
    """A frozen random network with a fixed seed: what architecture alone gives, without training."""

    maps = ("c3", "c2", "c1")
    has_fused = True

    def __init__(self, name: str = "random", seed: int = 0):
        self.name, self.seed = name, seed
        self.net = RandomConvNet(seed)

    def _features(self, x: torch.Tensor, texts: list[str]) -> dict[str, torch.Tensor]:
        return self.net(x)

    def describe(self) -> dict:
        return {**super().describe(), "seed": self.seed, "net": "3-stage conv (32, 64, 64) + S2-FPN width 32"}


# ---------------------------------------------------------------------------- model adapters


class BackboneSource(FeatureSource):
    """Any `FeatureBackbone` (+ optional S2-FPN): x in [0, 1] -> backbone(x, texts) -> maps; fused = fpn(maps).

    input_size: square side the backbone sees (frames are resized with the policy's own
    `preprocess_images`); None feeds the frames at their rendered size.
    maps: for a Robot-DIFT backbone, the U-Net taps to return (default: the backbone's own, plus
    those the FPN reads); other backbones return their fixed `maps`.
    """

    def __init__(
        self,
        backbone,
        fpn: nn.Module | None = None,
        name: str = "backbone",
        input_size: int | None = None,
        maps: Sequence[str] | None = None,
        batch_size: int = 8,
    ):
        from robot_dift.backbone.robot_dift import RobotDiftBackbone

        self.name, self.backbone, self.fpn, self.input_size = name, backbone.eval(), fpn, input_size
        if fpn is not None:
            fpn.eval()
        self.batch_size = batch_size
        self._tap_kw = isinstance(backbone, RobotDiftBackbone)
        wanted = tuple(maps) if maps is not None else tuple(backbone.maps)
        if fpn is not None:
            wanted = tuple(dict.fromkeys((*wanted, *fpn.config.maps)))
        if not self._tap_kw and maps is not None and set(maps) - set(backbone.maps):
            raise ValueError(
                f"{type(backbone).__name__} returns only {backbone.maps}; cannot give maps {tuple(maps)}"
            )
        self.maps = wanted if self._tap_kw else tuple(backbone.maps)
        self.has_fused = fpn is not None

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        if self.input_size is None or tuple(x.shape[-2:]) == (self.input_size, self.input_size):
            return x
        return F.interpolate(
            x, size=(self.input_size, self.input_size), mode="bilinear", antialias=True, align_corners=False
        ).clamp_(0, 1)

    def _raw(self, x: torch.Tensor, texts: list[str]) -> dict[str, torch.Tensor]:
        x = self._prepare(x)
        if self._tap_kw:
            return dict(self.backbone(x, texts, maps=self.maps))
        return dict(self.backbone(x, texts))

    def _features(self, x: torch.Tensor, texts: list[str]) -> dict[str, torch.Tensor]:
        maps = self._raw(x, texts)
        if self.fpn is not None:
            maps[FUSED] = self.fpn(maps)
        return maps

    def describe(self) -> dict:
        d = {**super().describe(), "backbone": type(self.backbone).__name__, "input_size": self.input_size}
        if self.fpn is not None:
            d["fpn"] = {
                "maps": list(self.fpn.config.maps),
                "width": self.fpn.config.width,
                "mode": self.fpn.config.mode,
            }
        return d


def readout_attention(readout, visual: torch.Tensor, text: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention probabilities of a `LanguageReadout`'s cross-attention, recomputed from its weights.

    visual (B, C_v, h, w) one view, text (B, N_l, C_l) -> (probs (B, heads, N_l, h w), out (B, N_l, C)),
    where out = the module's own `cross_attn` output; the tests check out against it, so a change in
    `readout/language.py` that this recomputation misses fails loudly rather than drawing wrong maps.
    """
    from robot_dift.readout.rope2d import grid_positions

    ca = readout.cross_attn
    h, w = visual.shape[-2:]
    x_v = readout.visual_adapter(rearrange(visual, "b c h w -> b (h w) c"))  # (B, HW, C)
    x_l = readout.text_adapter(text)  # (B, N_l, C)
    q = rearrange(ca.q(x_l), "n l (h d) -> n h l d", h=ca.heads)
    k, v = rearrange(ca.kv(x_v), "n t (two h d) -> two n h t d", two=2, h=ca.heads)
    if ca.rope is not None:
        positions = grid_positions(h, w, visual.device)
        k = ca.rope(k, positions)
        if ca.rope_values:
            v = ca.rope(v, positions)
    probs = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)  # (B, heads, N_l, HW)
    out = ca.out(rearrange(probs @ v, "n h l d -> n l (h d)"))
    return probs, out


class PolicySource(BackboneSource):
    """A saved policy (`robot_dift.policy.load_policy`): its backbone, S2-FPN, readout and action head.

    attention: the readout's cross-attention probabilities, mean over heads and the N_l text
    queries, as an (N, h, w) map over the fused grid (sums to 1 per frame). Only Robot-DIFT policies
    (S2-FPN + language readout) have it. actions: the head's DDIM trajectory for a static
    observation (the frame repeated To times), initial noise seeded so two captions share it.
    """

    def __init__(self, policy, name: str = "policy", batch_size: int = 8):
        super().__init__(
            policy.backbone, policy.fpn, name, input_size=policy.image_size, batch_size=batch_size
        )
        self.policy = policy.eval()
        self.has_attention = policy.fpn is not None and hasattr(policy.readout, "cross_attn")
        self.action_cameras = tuple(policy.camera_names)

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        from robot_dift.policy.policy import preprocess_images

        # the policy's own image path: quantise back to uint8, then its resize (train / eval / serve)
        return preprocess_images((x * 255).round().to(torch.uint8), self.input_size)

    @torch.no_grad()
    def attention(self, images: np.ndarray, texts: Sequence[str]) -> torch.Tensor:
        if not self.has_attention:
            raise NotImplementedError(f"policy {self.name!r} has no S2-FPN language readout")
        check_images(images, texts)
        fused = self(images, texts)[FUSED]  # (N, C, h, w)
        text = self.policy.readout_text(list(texts)).to(fused.dtype)  # (N, N_l, C_l)
        probs, _ = readout_attention(self.policy.readout, fused, text)
        return probs.mean(dim=(1, 2)).reshape(len(images), *fused.shape[-2:])  # (N, h, w)

    @torch.no_grad()
    def actions(
        self,
        views: Mapping[str, np.ndarray],
        texts: Sequence[str],
        states: np.ndarray | None = None,
        seed: int = 0,
    ) -> torch.Tensor:
        from robot_dift.constants import OBS_IMAGES, OBS_STATE, TASK

        missing = [c for c in self.action_cameras if c not in views]
        if missing:
            raise ValueError(
                f"policy {self.name!r} needs the cameras {self.action_cameras}; missing {missing}"
            )
        frames = np.stack([views[c] for c in self.action_cameras], axis=1)  # (N, V, H, W, 3)
        images = torch.from_numpy(frames).permute(0, 1, 4, 2, 3)  # (N, V, 3, H, W)
        t = self.policy.n_obs_steps
        obs = {OBS_IMAGES: images[:, None].expand(-1, t, -1, -1, -1, -1).contiguous(), TASK: list(texts)}
        if self.policy.use_state:
            if states is None:
                raise ValueError(f"policy {self.name!r} uses proprioception; pass states (N, Ds)")
            st = torch.as_tensor(np.asarray(states), dtype=torch.float32)[:, : self.policy.state_dim]
            obs[OBS_STATE] = st[:, None].expand(-1, t, -1).contiguous()
        gen = torch.Generator().manual_seed(seed)
        return self.policy.predict_trajectory(obs, gen).float().cpu()  # (N, H, Da)

    def describe(self) -> dict:
        return {**super().describe(), "policy": self.policy.name, "cameras": list(self.action_cameras)}


# ---------------------------------------------------------------------------- building from a spec


def _pixels(arg: str | None, name: str) -> FeatureSource:
    return PixelSource(name, stride=int(arg) if arg else 8)


def _random(arg: str | None, name: str) -> FeatureSource:
    return RandomSource(name, seed=int(arg) if arg else 0)


def _policy(arg: str | None, name: str) -> FeatureSource:
    from robot_dift.policy import load_policy

    if not arg:
        raise ValueError("policy:PATH needs the saved policy folder, e.g. policy:runs/stage2/policy")
    return PolicySource(load_policy(arg), name)


def _backbone(arg: str | None, name: str) -> FeatureSource:
    from robot_dift.backbone.robot_dift import RobotDiftBackbone
    from robot_dift.readout.s2fpn import S2FPN, FPNConfig

    if not arg:
        raise ValueError("backbone:PATH needs an exported Robot-DIFT backbone folder")
    backbone, fpn_config, fpn_state = RobotDiftBackbone.from_pretrained(arg)
    fpn = None
    if fpn_config:
        fpn = S2FPN(FPNConfig(**fpn_config), backbone.map_channels())
        if fpn_state:
            fpn.load_state_dict(fpn_state)
    return BackboneSource(backbone, fpn, name)


# spec prefix -> builder(argument after the colon or None, display name)
SOURCE_BUILDERS: dict[str, Callable[[str | None, str], FeatureSource]] = {
    "pixels": _pixels,
    "random": _random,
    "policy": _policy,
    "backbone": _backbone,
}


def source_name(spec: str) -> str:
    """Display name of a spec: 'pixels', 'random:3', 'policy:<folder name>'."""
    prefix, _, arg = spec.partition(":")
    if prefix in ("policy", "backbone") and arg:
        return f"{prefix}:{Path(arg.rstrip(os.sep)).name}"
    return spec


def load_source(spec: str, name: str | None = None) -> FeatureSource:
    """Build a source from 'pixels', 'random[:SEED]', 'policy:PATH' or 'backbone:PATH'."""
    prefix, _, arg = spec.partition(":")
    if prefix not in SOURCE_BUILDERS:
        raise ValueError(
            f"unknown feature source {spec!r}; use one of {', '.join(f'{p}[:ARG]' for p in SOURCE_BUILDERS)}"
        )
    return SOURCE_BUILDERS[prefix](arg or None, name or source_name(spec))
