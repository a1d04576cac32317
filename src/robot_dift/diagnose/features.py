"""What every diagnostic reads: a `FeatureSource` turns rendered frames (+ instructions) into named maps.

    source = load_source("pixels")          # grammar: SPEC_GRAMMAR (below)
    maps = source(images, texts)            # images (N, H, W, 3) uint8, texts: N strings
    maps["rgb"]                             # (N, C, h, w) float32 on the CPU, one per raw map
    maps.get("fused")                       # (N, C, h, w) the S2-FPN output, when the source has one
    source.primary                          # the map a policy reads: "fused", else its one/native map

Specs, `[LABEL=]KIND[:ARG]` (LABEL names the row; default: the spec, with folders shortened):

    pixels[:STRIDE]           raw pixels: rgb, rgb_s8 (STRIDE x area-downsampled), patch5 (primary)
    random[:SEED]             a frozen random 3-stage conv net + random S2-FPN (architecture alone)
    encoder:NAME[@SOURCE][#K=V;..]  a registry encoder at the tiny preset (`resolve_encoder("tiny",
                              NAME, SOURCE, **{K: V})`): random weights / the tiny random SD folder,
                              or SOURCE's weights (an SD/teacher folder for dift, dift-clean,
                              robot-dift; an export folder, whose S2-FPN is then the fused map);
                              K=V set config fields, e.g. #ensemble_size=8 (values parsed as JSON)
    backbone:EXPORT           any encoder export (`load_encoder`), with the S2-FPN a Stage I export carries
    policy:PATH               a saved policy: its encoder, fusion, readout attention and actions

A map covers the whole image (h x w cells over H x W pixels, the `metrics` pixel convention), so
any map can be compared with the simulator's ground-truth pixels. Optional capabilities, each
declared by a flag so that a kind skips a source *with a note* instead of silently:

    has_attention  -> attention(images, texts): (N, h, w) language-readout attention (sums to 1)
    action_cameras -> actions(views, texts, states, seed): (N, H, Da) predicted action trajectory
    stochastic     -> set_noise(seed, mode): the keyed noise of a stochastic encoder (raw DIFT)

Adding a source: subclass `FeatureSource`, implement `_features(x, texts, start)` (x float
(n, 3, H, W) in [0, 1]; images start.. of the call), and register a builder in `SOURCE_BUILDERS`
(spec prefix -> builder(argument, name)).
"""

from __future__ import annotations

import dataclasses
import json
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

from robot_dift.constants import OBS_IMAGES, OBS_STATE, TASK
from robot_dift.hub import resolve_source
from robot_dift.policy import load_policy
from robot_dift.readout.language import LanguageReadout
from robot_dift.readout.rope2d import grid_positions
from robot_dift.readout.s2fpn import S2FPN, FPNConfig
from robot_dift.readout.spatial_softmax import MapSelect
from robot_dift.rng import STREAM_ENCODER_NOISE, KeyedRandom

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
    stochastic: bool = False  # draws noise (EncoderSource of raw DIFT); seeded by set_noise

    def set_noise(self, seed: int, mode: str = "per-image") -> None:
        """Seed a stochastic source's noise (a no-op for deterministic sources)."""
        return None

    @property
    def primary(self) -> str:
        """The map a policy would read: the fused map when there is one, else the finest raw map."""
        return FUSED if self.has_fused else self.maps[-1]

    @property
    def all_maps(self) -> tuple[str, ...]:
        return (*self.maps, FUSED) if self.has_fused else tuple(self.maps)

    @abstractmethod
    def _features(self, x: torch.Tensor, texts: list[str], start: int = 0) -> dict[str, torch.Tensor]:
        """x float (n, 3, H, W) in [0, 1], images start .. start + n - 1 of the call -> {map: (n, C, h, w)} (+ FUSED)."""

    @torch.no_grad()
    def __call__(self, images: np.ndarray, texts: Sequence[str]) -> dict[str, torch.Tensor]:
        check_images(images, texts)
        out: dict[str, list[torch.Tensor]] = {}
        for i in range(0, len(images), self.batch_size):
            feats = self._features(
                to_float(images[i : i + self.batch_size]), list(texts[i : i + self.batch_size]), i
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

    def _features(self, x: torch.Tensor, texts: list[str], start: int = 0) -> dict[str, torch.Tensor]:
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

    def _features(self, x: torch.Tensor, texts: list[str], start: int = 0) -> dict[str, torch.Tensor]:
        return self.net(x)

    def describe(self) -> dict:
        return {**super().describe(), "seed": self.seed, "net": "3-stage conv (32, 64, 64) + S2-FPN width 32"}


# ---------------------------------------------------------------------------- model adapters

NOISE_MODES = ("per-image", "shared")


class EncoderSource(FeatureSource):
    """Any registry `Encoder` (+ optional fusion, e.g. its Stage I S2-FPN): frames -> maps; fused = fpn(maps).

    Frames go through the policy's own image path (`preprocess_images` to `encoder.input_size`),
    then `encode_inputs` and `forward_inputs(inputs, texts, maps, noise)`.

    maps: raw maps to return (default: the encoder's own `maps`, its `native_map` when there is no
    fusion, and every map the fusion reads), ordered coarse to fine as the encoder lists them.
    fpn: an `S2FPN` (its output is FUSED and the primary map), a `MapSelect` (a readout that reads
    one raw map: that map is the primary, no FUSED), or None (primary: the encoder's native map).

    A stochastic encoder (raw DIFT) gets keyed noise: image i of every call draws
    `KeyedRandom(seed, 0, [i]).randn(noise_shape[1:], STREAM_ENCODER_NOISE)` ("per-image": frames
    of one call get independent draws, the same frame position in two calls the same draw, so a
    caption swap or a perturbation set is compared under common noise) or key 0 for all ("shared":
    every frame the same draw). `set_noise` (called by `config.new_result` with the run's
    `DiagnoseConfig.seed` / `encoder_noise`) fixes both, so every number follows from the command.
    """

    def __init__(
        self,
        encoder,
        fpn: nn.Module | None = None,
        name: str = "encoder",
        maps: Sequence[str] | None = None,
        batch_size: int = 8,
        seed: int = 0,
        noise: str = "per-image",
    ):
        self.name, self.encoder, self.fpn, self.batch_size = name, encoder.eval(), fpn, batch_size
        if fpn is not None:
            fpn.eval()
        self.has_fused = isinstance(fpn, S2FPN)
        if fpn is not None and not isinstance(fpn, S2FPN | MapSelect):
            raise TypeError(f"fpn must be an S2FPN, a MapSelect or None; got {type(fpn).__name__}")
        read = tuple(fpn.config.maps) if self.has_fused else (fpn.name,) if fpn is not None else ()
        wanted = set(encoder.check_maps(maps) if maps is not None else encoder.maps) | set(read)
        if fpn is None:
            wanted.add(encoder.native_map)
        self.maps = tuple(m for m in encoder.available_maps if m in wanted)
        self._primary = None if self.has_fused else read[0] if read else encoder.native_map
        self.set_noise(seed, noise)

    @property
    def primary(self) -> str:
        return FUSED if self.has_fused else self._primary

    @property
    def stochastic(self) -> bool:
        return bool(self.encoder.stochastic)

    def set_noise(self, seed: int, mode: str = "per-image") -> None:
        if mode not in NOISE_MODES:
            raise ValueError(f"encoder noise {mode!r}; choose from {', '.join(NOISE_MODES)}")
        self.noise_seed, self.noise_mode = int(seed), mode

    def _noise(self, inputs: torch.Tensor, start: int) -> torch.Tensor | None:
        shape = self.encoder.noise_shape(inputs) if self.stochastic else None
        if shape is None:
            return None
        n = inputs.shape[0]
        ids = list(range(start, start + n)) if self.noise_mode == "per-image" else [0] * n
        return KeyedRandom(self.noise_seed, 0, ids, inputs.device).randn(shape[1:], STREAM_ENCODER_NOISE)

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        # lazy: keeps 'diagnose --help' free of transformers/diffusers
        from robot_dift.policy.policy import preprocess_images

        # the policy's own image path: quantise back to uint8 (exact: x came from uint8), then its resize
        return preprocess_images((x * 255).round().to(torch.uint8), self.encoder.input_size)

    def _raw(self, x: torch.Tensor, texts: list[str], start: int) -> dict[str, torch.Tensor]:
        inputs = self.encoder.encode_inputs(self._prepare(x))
        out = self.encoder.forward_inputs(inputs, texts, self.maps, self._noise(inputs, start))
        return dict(out.maps)

    def _features(self, x: torch.Tensor, texts: list[str], start: int = 0) -> dict[str, torch.Tensor]:
        maps = self._raw(x, texts, start)
        if self.has_fused:
            maps[FUSED] = self.fpn(maps)
        return maps

    def describe(self) -> dict:
        enc = self.encoder
        d = {
            **super().describe(),
            "primary": self.primary,
            "encoder": enc.config.name,
            "encoder_class": type(enc).__name__,
            "encoder_config": enc.config.to_dict(),
            "input_size": enc.input_size,
            "native_map": enc.native_map,
            "stochastic": self.stochastic,
        }
        if self.stochastic:
            d["noise"] = {
                "seed": self.noise_seed,
                "mode": self.noise_mode,
                "key": "robot_dift.rng.KeyedRandom(seed, 0, [image index in the call]), STREAM_ENCODER_NOISE"
                if self.noise_mode == "per-image"
                else "robot_dift.rng.KeyedRandom(seed, 0, [0]) for every image, STREAM_ENCODER_NOISE",
            }
        if self.has_fused:
            cfg = self.fpn.config
            d["fpn"] = {"maps": list(cfg.maps), "width": cfg.width, "mode": cfg.mode}
        elif self.fpn is not None:
            d["readout_map"] = self.fpn.name
        return d


def readout_attention(readout, visual: torch.Tensor, text: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention probabilities of a `LanguageReadout`'s cross-attention, recomputed from its weights.

    visual (B, C_v, h, w) one view, text (B, N_l, C_l) -> (probs (B, heads, N_l, h w), out (B, N_l, C)),
    where out = the module's own `cross_attn` output; the tests check out against it, so a change in
    `readout/language.py` that this recomputation misses fails loudly rather than drawing wrong maps.
    """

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


class PolicySource(EncoderSource):
    """A saved policy (`robot_dift.policy.load_policy`): its encoder, readout fusion (S2-FPN or the one
    map a native readout reads), language readout and action head.

    attention: the language readout's cross-attention probabilities, mean over heads and the N_l
    text queries, as an (N, h, w) map over the fused grid (sums to 1 per frame). Policies with an
    S2-FPN-family fusion and the language readout have it; a spatial-softmax readout (ResNet's
    native) has none. actions: the head's DDIM trajectory for a static observation (the frame
    repeated To times); the generator (encoder noise, then action noise) is seeded, so two captions share it.
    """

    def __init__(
        self, policy, name: str = "policy", batch_size: int = 8, seed: int = 0, noise: str = "per-image"
    ):
        super().__init__(
            policy.encoder,
            policy.fpn,
            name,
            batch_size=batch_size,
            seed=seed,
            noise=noise,
        )
        self.policy = policy.eval()
        self.has_attention = self.has_fused and isinstance(policy.readout, LanguageReadout)
        self.action_cameras = tuple(policy.camera_names)

    @torch.no_grad()
    def attention(self, images: np.ndarray, texts: Sequence[str]) -> torch.Tensor:
        if not self.has_attention:
            raise NotImplementedError(
                f"policy {self.name!r} has no language-readout attention (readout {type(self.policy.readout).__name__})"
            )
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
        return {
            **super().describe(),
            "policy": self.policy.name,
            "readout_kind": self.policy.config.readout_kind,
            "readout": type(self.policy.readout).__name__,
            "cameras": list(self.action_cameras),
        }


# ---------------------------------------------------------------------------- building from a spec

PRESET = "tiny"  # `encoder:NAME` builds the registry entry at this preset's scale (CPU-scale diagnostics)


def _pixels(arg: str | None, name: str) -> FeatureSource:
    return PixelSource(name, stride=int(arg) if arg else 8)


def _random(arg: str | None, name: str) -> FeatureSource:
    return RandomSource(name, seed=int(arg) if arg else 0)


def _policy(arg: str | None, name: str) -> FeatureSource:
    if not arg:
        raise ValueError("policy:PATH needs the saved policy folder, e.g. policy:runs/stage2/policy")
    return PolicySource(load_policy(arg), name)


def export_fpn(path: str | os.PathLike, encoder) -> nn.Module | None:
    """The S2-FPN an encoder export carries (a Stage I export: extras["fpn"] + fpn.safetensors), or None."""
    from safetensors.torch import load_file  # lazy: heavy dependency (safetensors.torch pulls torch)

    # lazy: keeps 'diagnose --help' free of transformers/diffusers
    from robot_dift.encoders import export_extras
    from robot_dift.policy.policy import FPN_FILE

    extras = export_extras(path)
    if not extras.get("fpn"):
        return None
    file = resolve_source(path, "encoder export") / f"{FPN_FILE}.safetensors"
    if not file.is_file():
        raise FileNotFoundError(
            f"{path}: encoder.json records an S2-FPN but {file.name} is missing; a random S2-FPN would "
            f"be diagnosed in its place"
        )
    fpn = S2FPN(FPNConfig.from_dict(extras["fpn"]), encoder.map_channels())
    fpn.load_state_dict(load_file(str(file)))
    return fpn


def _backbone(arg: str | None, name: str) -> FeatureSource:
    # lazy: keeps 'diagnose --help' free of transformers/diffusers
    from robot_dift.encoders import load_encoder
    from robot_dift.policy.policy import ENCODER_DIR, POLICY_CONFIG

    if not arg:
        raise ValueError("backbone:PATH needs an encoder export folder (e.g. a Stage I run's backbone_ema)")
    if (Path(arg) / POLICY_CONFIG).is_file():
        raise ValueError(
            f"{arg} is a saved policy: use policy:{arg} (or backbone:{Path(arg) / ENCODER_DIR} for its encoder alone)"
        )
    encoder = load_encoder(arg)
    return EncoderSource(encoder, export_fpn(arg, encoder), name)


def encoder_fields(text: str) -> dict[str, object]:
    """'ensemble_size=8;timestep=261' -> {"ensemble_size": 8, "timestep": 261} (values as JSON when
    they parse as JSON, else strings)."""

    fields: dict[str, object] = {}
    for item in filter(None, (t.strip() for t in text.split(";"))):
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"encoder field {item!r}: write KEY=VALUE (several joined by ';')")
        try:
            fields[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            fields[key.strip()] = value
    return fields


def _encoder(arg: str | None, name: str) -> FeatureSource:
    # lazy: keeps 'diagnose --help' free of transformers/diffusers
    from robot_dift.encoders import ENCODERS, build_encoder, export_config
    from robot_dift.presets import resolve_encoder

    if not arg:
        raise ValueError(f"encoder:NAME[@SOURCE][#K=V;...] needs a registry name: {', '.join(ENCODERS)}")
    arg, _, extra = arg.partition("#")
    entry, _, source = arg.partition("@")
    fields = encoder_fields(extra)
    try:
        config = resolve_encoder(PRESET, entry, source or None, **fields)
    except TypeError as err:  # a field the config class does not have
        # lazy: keeps 'diagnose --help' free of transformers/diffusers
        from robot_dift.encoders import get_spec

        known = [f.name for f in dataclasses.fields(get_spec(entry).config_class) if f.name != "name"]
        raise ValueError(
            f"encoder:{entry}: bad field in {sorted(fields)} ({err}); fields: {', '.join(known)}"
        ) from err
    encoder = build_encoder(config)
    fpn = export_fpn(source, encoder) if source and export_config(source) is not None else None
    return EncoderSource(encoder, fpn, name)


# spec prefix -> builder(argument after the colon or None, display name)
SOURCE_BUILDERS: dict[str, Callable[[str | None, str], FeatureSource]] = {
    "pixels": _pixels,
    "random": _random,
    "encoder": _encoder,
    "backbone": _backbone,
    "policy": _policy,
}
SPEC_GRAMMAR = (
    "[LABEL=]pixels[:STRIDE] | random[:SEED] | encoder:NAME[@SOURCE][#KEY=VALUE[;KEY=VALUE]] | "
    "backbone:EXPORT | policy:PATH"
)


def split_label(spec: str) -> tuple[str | None, str]:
    """'LABEL=SPEC' -> (LABEL, SPEC); a spec without a label (no '=' before its first ':') -> (None, SPEC)."""
    head = spec.split(":", 1)[0]
    if "=" in head:
        label, _, rest = spec.partition("=")
        if not label or not rest:
            raise ValueError(f"feature source {spec!r}: LABEL=SPEC needs both a label and a spec")
        return label, rest
    return None, spec


def _path_name(path: str, parts: int = 1) -> str:
    return "/".join(Path(path.rstrip(os.sep)).parts[-parts:])


def source_name(spec: str, parts: int = 1) -> str:
    """Display name of a spec: its LABEL, else 'pixels', 'random:3', 'encoder:dift@<folder>',
    'backbone:<folder>', 'policy:<folder>' (`parts` trailing path components)."""
    label, spec = split_label(spec)
    if label:
        return label
    prefix, _, arg = spec.partition(":")
    if prefix in ("policy", "backbone") and arg:
        return f"{prefix}:{_path_name(arg, parts)}"
    if prefix == "encoder" and "@" in arg:
        arg, hash_, extra = arg.partition("#")
        entry, _, source = arg.partition("@")
        return f"encoder:{entry}@{_path_name(source, parts)}{hash_}{extra}"
    return spec


def source_names(specs: Sequence[str]) -> list[str]:
    """Display names of several specs, unique: colliding names take more trailing path components
    (runs/a/backbone_ema and runs/b/backbone_ema -> backbone:a/backbone_ema, backbone:b/backbone_ema)."""
    specs = list(specs)
    parts = [1] * len(specs)
    for _ in range(64):
        names = [source_name(s, p) for s, p in zip(specs, parts, strict=True)]
        clash = [i for i, n in enumerate(names) if names.count(n) > 1]
        if not clash:
            return names
        grown = False
        for i in clash:
            if source_name(specs[i], parts[i] + 1) != names[i]:
                parts[i] += 1
                grown = True
        if not grown:
            break
    dup = sorted({n for n in names if names.count(n) > 1})
    raise ValueError(f"feature sources repeat: {dup}; drop the duplicate or name them LABEL=SPEC")


def load_source(spec: str, name: str | None = None) -> FeatureSource:
    """Build a source from a spec (`SPEC_GRAMMAR`)."""
    label, bare = split_label(spec)
    prefix, _, arg = bare.partition(":")
    if prefix not in SOURCE_BUILDERS:
        raise ValueError(f"unknown feature source {bare!r}; use {SPEC_GRAMMAR}")
    return SOURCE_BUILDERS[prefix](arg or None, name or source_name(spec))


def load_sources(specs: Sequence[str]) -> list[FeatureSource]:
    """Sources for several specs, with unique display names (`source_names`)."""
    return [load_source(s, n) for s, n in zip(specs, source_names(specs), strict=True)]
