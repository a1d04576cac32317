"""The Robot-DIFT policy: backbone -> S2-FPN -> language readout -> diffusion-policy head.

    images (B, To, V, 3, h, w) uint8 --preprocess--> (B To V, 3, S, S) in [0, 1]
    backbone (Student)  -> {us3, us6, us8}            one pass, all views and frames batched
    S2-FPN              -> M_v (B To V, C, H, W)
    readout (+ CLIP text of the instruction) -> e (B To, E); max over the V views inside
    global_cond = [e_1 .. e_To (, state_1 .. state_To)]   (B, To E (+ To Ds))
    head: DDIM over (B, H, Da) normalised actions -> unnormalised; executed = [To-1, To-1+Ta)

Paper symbols -> code: To = n_obs_steps, H = horizon, Ta = n_action_steps (Table S1: 2 / 16 / 8).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from einops import rearrange
from safetensors.torch import load_file, save_file
from torch import nn

from robot_dift.backbone.base import FeatureBackbone
from robot_dift.backbone.robot_dift import RobotDiftBackbone, RobotDiftBackboneConfig
from robot_dift.backbone.sd import load_clip_text
from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.constants import ACTION, ACTION_IS_PAD, OBS_FEATURES, OBS_IMAGES, OBS_LATENTS, OBS_STATE, TASK
from robot_dift.data.stats import MinMaxNormalizer
from robot_dift.io_utils import atomic_dir
from robot_dift.policy.dp_encoder import ResNetGN, SpatialSoftmaxReadout
from robot_dift.policy.head import DiffusionActionHead, HeadConfig
from robot_dift.policy.history import Frame, ObservationHistory
from robot_dift.readout.language import LanguageReadout, ReadoutConfig
from robot_dift.readout.s2fpn import S2FPN, FPNConfig

POLICY_CONFIG = "policy_config.json"
POLICY_WEIGHTS = "policy.safetensors"
_EPS = 1e-8  # a data range at most this wide is a constant dimension (normalises to 0, restores exactly)


@dataclass
class PolicyConfig:
    preset: str = "tiny"
    encoder: Literal["robot_dift", "dp_resnet"] = "robot_dift"  # dp_resnet: Diffusion Policy's ResNet-18-GN
    resnet_width: int = 64  # dp_resnet only: 64 = ResNet-18; smaller = a narrower ResNet of the same design
    sd_source: str | None = None  # overrides the preset's diffusion components (hub id or folder)
    backbone_dir: str | None = None  # an exported Robot-DIFT backbone (Stage II); wins over sd_source
    init_fpn_from_backbone: bool = True  # start S2-FPN from the backbone export's (when it has one)
    clip_text_source: str | None = None  # overrides the preset's readout text tower
    camera_names: tuple[str, ...] = ("corner", "gripperPOV")
    image_size: int | None = None  # square side fed to the backbone; None = the preset's
    n_obs_steps: int = 2  # To
    horizon: int = 16  # H
    n_action_steps: int = 8  # Ta
    action_dim: int = 4  # Da
    use_state: bool = False  # proprioception (off in the paper's preset)
    state_dim: int = 0
    freeze_backbone: bool = False  # Stage II: the Student is frozen
    backbone: RobotDiftBackboneConfig = field(default_factory=RobotDiftBackboneConfig)
    fpn: FPNConfig | None = None  # None = the preset's
    readout: ReadoutConfig | None = None
    head: HeadConfig | None = None

    def __post_init__(self):
        from robot_dift.presets import get_preset

        preset = get_preset(self.preset)
        self.camera_names = tuple(self.camera_names)
        self.image_size = self.image_size or preset.image_size
        self.fpn = self.fpn or FPNConfig(**asdict(preset.fpn))
        self.readout = self.readout or ReadoutConfig(**asdict(preset.readout))
        self.head = self.head or HeadConfig(**asdict(preset.head))
        if self.encoder not in ("robot_dift", "dp_resnet"):
            raise ValueError(f"{self.encoder=}; allowed: 'robot_dift', 'dp_resnet'")
        if not self.camera_names:
            raise ValueError("camera_names is empty; give at least one camera")
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError(
                f"need n_obs_steps >= 1 and n_action_steps >= 1; got {self.n_obs_steps=}, "
                f"{self.n_action_steps=}"
            )
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"executed slice [To-1, To-1+Ta) = [{self.n_obs_steps - 1}, "
                f"{self.n_obs_steps - 1 + self.n_action_steps}) exceeds {self.horizon=}"
            )
        if self.use_state and self.state_dim <= 0:
            raise ValueError(f"use_state=True needs state_dim > 0; got {self.state_dim=}")
        if self.action_dim <= 0:
            raise ValueError(f"{self.action_dim=} must be > 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        nested = {
            "backbone": RobotDiftBackboneConfig,
            "fpn": FPNConfig,
            "readout": ReadoutConfig,
            "head": HeadConfig,
        }
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown PolicyConfig keys {sorted(unknown)}")
        kwargs = dict(data)
        for key, klass in nested.items():
            if kwargs.get(key) is not None and not is_dataclass(kwargs[key]):
                kwargs[key] = klass(**kwargs[key])
        return cls(**kwargs)


def preprocess_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (..., 3, h, w) -> float [0, 1] (..., 3, size, size); the one image path of train/eval/serve."""
    if images.dtype != torch.uint8:
        raise ValueError(f"{OBS_IMAGES} must be uint8 (0..255); got {images.dtype}")
    if images.shape[-3] != 3:
        raise ValueError(
            f"{OBS_IMAGES} must have 3 channels at dim -3 (..., 3, h, w); got {tuple(images.shape)}"
        )
    lead = images.shape[:-3]
    x = images.reshape(-1, *images.shape[-3:]).float().div_(255.0)  # (N, 3, h, w)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False).clamp_(
            0, 1
        )
    return x.reshape(*lead, 3, size, size)


class RobotDiftPolicy(nn.Module):
    """Implements `robot_dift.policy.interface.VisuomotorPolicy`."""

    def __init__(
        self,
        config: PolicyConfig,
        backbone: FeatureBackbone | None = None,
        readout_text: CachedTextEncoder | None = None,
        fpn_state: Mapping[str, torch.Tensor] | None = None,
    ):
        super().__init__()
        from robot_dift.presets import get_preset, resolve_clip_text_source, resolve_sd_source

        self.config = config
        preset = get_preset(config.preset)
        if backbone is None and config.encoder == "dp_resnet":
            backbone = ResNetGN(config.resnet_width)
        elif backbone is None:
            if config.backbone_dir:
                backbone, _, fpn_state = RobotDiftBackbone.from_pretrained(config.backbone_dir)
            else:
                backbone = RobotDiftBackbone.from_source(
                    config.sd_source or resolve_sd_source(preset), config.backbone
                )
        self.backbone = backbone
        if config.freeze_backbone:
            self.backbone.freeze()
        if readout_text is None:
            readout_text = CachedTextEncoder(
                *load_clip_text(config.clip_text_source or resolve_clip_text_source(preset))
            )
        self.readout_text = readout_text
        if config.encoder == "dp_resnet":
            self.fpn = None  # Diffusion Policy's encoder pools each view with a spatial softmax instead
            self.readout = SpatialSoftmaxReadout(
                backbone.map_channels()["res4"],
                len(config.camera_names),
                readout_text.dim,
                out_dim=config.readout.out_dim,
            )
        else:
            self.fpn = S2FPN(config.fpn, backbone.map_channels())
            if fpn_state and config.init_fpn_from_backbone:
                self.fpn.load_state_dict(fpn_state)
            self.readout = LanguageReadout(config.readout, self.fpn.out_channels, readout_text.dim)
        cond_dim = config.n_obs_steps * (self.readout.out_dim + (config.state_dim if config.use_state else 0))
        self.head = DiffusionActionHead(config.head, config.action_dim, config.horizon, cond_dim)
        # min/max -> [-1, 1], stored with the checkpoint; set from the training data by set_normalization
        self.action_norm = MinMaxNormalizer(
            -torch.ones(config.action_dim), torch.ones(config.action_dim), _EPS
        )
        ds = max(config.state_dim, 1)
        self.state_norm = MinMaxNormalizer(-torch.ones(ds), torch.ones(ds), _EPS)

    # -- protocol attributes ----------------------------------------------------------------------
    n_obs_steps = property(lambda self: self.config.n_obs_steps)
    horizon = property(lambda self: self.config.horizon)
    n_action_steps = property(lambda self: self.config.n_action_steps)
    action_dim = property(lambda self: self.config.action_dim)
    camera_names = property(lambda self: self.config.camera_names)
    image_size = property(lambda self: self.config.image_size)
    use_state = property(lambda self: self.config.use_state)
    state_dim = property(lambda self: self.config.state_dim if self.config.use_state else 0)

    @property
    def name(self) -> str:
        return (
            "Robot-DIFT"
            if self.config.encoder == "robot_dift"
            else f"DP ResNet-GN (width {self.config.resnet_width})"
        )

    def reset(self) -> None:
        """No per-episode state: the observation history is passed in each batch."""

    # -- normalisation (stored with the checkpoint) ----------------------------------------------
    def set_normalization(self, action_min, action_max, state_min=None, state_max=None) -> None:
        """Per-dimension min/max of the training data; actions (and state) map to [-1, 1]."""
        self.action_norm.load_state_dict(MinMaxNormalizer(action_min, action_max, _EPS).state_dict())
        if state_min is not None:
            self.state_norm.load_state_dict(MinMaxNormalizer(state_min, state_max, _EPS).state_dict())

    @property
    def device(self) -> torch.device:
        return self.action_norm.min.device

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return self.action_norm.normalize(actions)

    def unnormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return self.action_norm.unnormalize(actions)

    # -- observation encoding ---------------------------------------------------------------------
    def _check_obs(self, obs: Mapping[str, Any]) -> tuple[int, int, int]:
        key = next((k for k in (OBS_FEATURES, OBS_LATENTS, OBS_IMAGES) if k in obs), None)
        if key is None:
            raise KeyError(
                f"observation batch lacks {OBS_IMAGES!r} (or cached {OBS_LATENTS!r} / {OBS_FEATURES!r}); "
                f"keys: {sorted(obs)}"
            )
        frames = obs[key]
        if key == OBS_FEATURES:
            needed = self.fpn.config.maps if self.fpn is not None else ()
            missing = [m for m in needed if m not in frames] or (
                [] if needed else ["(this encoder has no S2-FPN)"]
            )
            if missing:
                raise KeyError(f"{OBS_FEATURES} lacks the maps {missing} this policy's S2-FPN reads")
            frames = frames[needed[0]]
        if frames.ndim != 6:
            raise ValueError(f"{key} must be (B, To, V, C, h, w); got {tuple(frames.shape)}")
        b, t, v = frames.shape[:3]
        if t != self.n_obs_steps or v != len(self.camera_names):
            raise ValueError(
                f"{key} has To={t}, V={v}; this policy needs To={self.n_obs_steps}, "
                f"V={len(self.camera_names)} ({', '.join(self.camera_names)})"
            )
        tasks = obs.get(TASK)
        if tasks is None or isinstance(tasks, str) or len(tasks) != b:
            raise ValueError(f"{TASK!r} must be a list of {b} instruction strings; got {tasks!r}")
        if self.use_state and OBS_STATE not in obs:
            raise KeyError(f"this policy uses proprioception: the batch needs {OBS_STATE!r} (B, To, Ds)")
        return b, t, v

    def encode_latents(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 frames (..., 3, h, w) -> cached-able VAE latents (..., c, h', w') (frozen VAE, no grad)."""
        if not isinstance(self.backbone, RobotDiftBackbone):
            raise TypeError(f"{type(self.backbone).__name__} has no latent stage")
        lead = images.shape[:-3]
        x = preprocess_images(images.to(self.device), self.image_size).flatten(0, -4)
        z = self.backbone.encode_latents(x, "0_1")
        return z.reshape(*lead, *z.shape[1:])

    def encode_frames(
        self,
        frames: torch.Tensor | Mapping[str, torch.Tensor],
        tasks: list[str],
        latents: bool = False,
        extra_maps: tuple[str, ...] = (),
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        """Per-frame observation embedding: frames (N, V, 3, h, w) uint8 (or latents (N, V, c, h', w')
        with `latents=True`) and N instructions -> (e (N, E), backbone features).

        All N*V images go through the backbone in one batched pass; the readout maxes over views.
        Features: {"maps": {name: (N V, C, H, W)}, and for Robot-DIFT "z0", "text_emb"}.
        """
        precomputed = isinstance(frames, Mapping)  # cached frozen-backbone maps {name: (N, V, C, H, W)}
        n, v = (next(iter(frames.values())) if precomputed else frames).shape[:2]
        device = self.device
        texts = [task for task in tasks for _ in range(v)]  # caption per image
        maps = tuple(dict.fromkeys((*(self.fpn.config.maps if self.fpn else ()), *extra_maps)))
        features: dict[str, Any] = {}
        if precomputed:
            backbone_maps = {k: frames[k].to(device).flatten(0, 1).float() for k in maps}  # (N V, C, H, W)
        elif isinstance(self.backbone, RobotDiftBackbone):
            if latents:
                z0 = frames.to(device).flatten(0, 1).float()  # (N V, c, h', w')
            else:
                z0 = self.backbone.encode_latents(
                    preprocess_images(frames.to(device), self.image_size).flatten(0, 1)
                )
            text_emb = self.backbone.text_embeddings(texts, z0.shape[0])
            backbone_maps = self.backbone.forward_latents(z0, maps=maps, text_emb=text_emb)
            features.update(z0=z0, text_emb=text_emb)
        else:
            if latents:
                raise ValueError(f"{type(self.backbone).__name__} takes images, not cached latents")
            flat = preprocess_images(frames.to(device), self.image_size).flatten(0, 1)  # (N V, 3, S, S)
            backbone_maps = self.backbone(flat, texts)
        features["maps"] = backbone_maps
        visual = (
            self.fpn(backbone_maps) if self.fpn is not None else backbone_maps["res4"]
        )  # M_v (N V, C, H, W)
        fused = rearrange(visual, "(n v) c h w -> n v c h w", v=v)
        text_tokens = self.readout_text(list(tasks)).to(fused.dtype)  # (N, N_l, C_l), cached per instruction
        return self.readout(fused, text_tokens), features  # (N, E)

    def encode_obs(
        self, obs: Mapping[str, Any], return_features: bool = False, extra_maps: tuple[str, ...] = ()
    ):
        """Observation batch -> global conditioning (B, To*E (+ To*Ds)).

        Uses OBS_LATENTS (cached VAE latents) when present, else OBS_IMAGES. With
        `return_features`, also returns the backbone features of the one pass over all B*To*V
        images (so Stage I aligns exactly the maps the policy used).
        """
        b, t, v = self._check_obs(obs)
        cached = OBS_LATENTS in obs
        if OBS_FEATURES in obs:
            frames = {k: m.flatten(0, 1) for k, m in obs[OBS_FEATURES].items()}  # {name: (B To, V, C, H, W)}
        else:
            frames = obs[OBS_LATENTS if cached else OBS_IMAGES].flatten(0, 1)  # (B To, V, ...)
        tasks = [task for task in obs[TASK] for _ in range(t)]
        emb, features = self.encode_frames(frames, tasks, latents=cached, extra_maps=extra_maps)  # (B To, E)
        state = None
        if self.use_state:
            state = obs[OBS_STATE].to(emb.device).float()  # (B, To, Ds)
            if state.shape != (b, t, self.config.state_dim) or not torch.isfinite(state).all():
                raise ValueError(
                    f"{OBS_STATE} must be finite (B={b}, To={t}, Ds={self.config.state_dim}); got {tuple(state.shape)}"
                )
        cond = self.conditioning(rearrange(emb, "(b t) e -> b t e", b=b), state)
        return (cond, features) if return_features else cond

    def conditioning(self, emb: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Per-frame embeddings (B, To, E) (+ raw state (B, To, Ds)) -> the head's global conditioning
        (B, To E (+ To Ds)) in fp32: [e_1 .. e_To, normalised s_1 .. s_To]."""
        cond = [emb.flatten(1).float()]
        if self.use_state:
            if state is None:
                raise ValueError(
                    f"this policy uses proprioception: pass the state (B, To, {self.config.state_dim})"
                )
            cond.append(self.state_norm.normalize(state.float()).flatten(1))
        return torch.cat(cond, dim=-1)

    # -- training / inference ---------------------------------------------------------------------
    def compute_loss(
        self,
        batch: Mapping[str, Any],
        generator: torch.Generator | None = None,
        extra_maps: tuple[str, ...] = (),
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        """L_policy (epsilon MSE on normalised actions) and the backbone features for alignment."""
        if ACTION not in batch:
            raise KeyError(f"training batch lacks {ACTION!r}")
        cond, features = self.encode_obs(batch, return_features=True, extra_maps=extra_maps)
        actions = self.normalize_actions(batch[ACTION].to(cond.device).float())  # (B, H, Da)
        if actions.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"{ACTION} must be (B, H={self.horizon}, Da={self.action_dim}); got {tuple(actions.shape)}"
            )
        pad = batch.get(ACTION_IS_PAD)
        loss = self.head.loss(cond, actions, pad.to(cond.device) if pad is not None else None, generator)
        return loss, features

    @torch.no_grad()
    def predict_trajectory(
        self, obs: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(B, H, Da) raw actions."""
        cond = self.encode_obs(obs)
        return self.unnormalize_actions(self.head.sample(cond, generator))

    @torch.no_grad()
    def predict_action_chunk(
        self, obs: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(B, Ta, Da): predicted indices To-1 .. To-1+Ta-1, as Diffusion Policy executes them."""
        start = self.n_obs_steps - 1
        return self.predict_trajectory(obs, generator)[:, start : start + self.n_action_steps]

    # -- planning from episode histories (evaluation, serving) -----------------------------------
    @torch.inference_mode()
    def embed_histories(
        self, histories: Sequence[ObservationHistory], tasks: Sequence[str]
    ) -> tuple[torch.Tensor, int]:
        """Per-frame embeddings (B, To, E) of B histories, conditioned on each row's instruction, and
        how many frames had to be embedded now: frames embedded by an earlier plan (for the same
        instruction) are reused, and all new frames of all rows go through the backbone in one pass."""
        windows = [h.window for h in histories]
        todo: dict[tuple[int, str], tuple[Frame, str]] = {}
        for window, task in zip(windows, tasks, strict=True):
            for frame in window:
                if task not in frame.embeddings:
                    todo.setdefault((id(frame), task), (frame, task))
        if todo:
            frames, frame_tasks = zip(*todo.values(), strict=True)
            emb, _ = self.encode_frames(torch.stack([f.images for f in frames]), list(frame_tasks))  # (M, E)
            for frame, task, e in zip(frames, frame_tasks, emb, strict=True):
                frame.embeddings[task] = e
        emb = torch.stack(
            [torch.stack([f.embeddings[t] for f in w]) for w, t in zip(windows, tasks, strict=True)]
        )  # (B, To, E)
        return emb, len(todo)

    def history_state(self, histories: Sequence[ObservationHistory]) -> torch.Tensor | None:
        """(B, To, Ds) raw proprioception of the histories' windows (None without proprioception)."""
        if not self.use_state:
            return None
        return torch.stack([torch.stack([f.state for f in h.window]) for h in histories]).to(self.device)

    @torch.inference_mode()
    def plan(
        self,
        histories: Sequence[ObservationHistory],
        tasks: Sequence[str],
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """(B, H, Da) raw actions: `predict_trajectory` of the collated histories, each frame embedded once."""
        emb, _ = self.embed_histories(histories, tasks)
        cond = self.conditioning(emb, self.history_state(histories))
        return self.unnormalize_actions(self.head.sample(cond, generator))

    # -- persistence ------------------------------------------------------------------------------
    def _own_state(self) -> dict[str, torch.Tensor]:
        # a Robot-DIFT backbone is saved as its own diffusers folder; any other backbone goes in here
        skip = (
            ("backbone.", "readout_text.")
            if isinstance(self.backbone, RobotDiftBackbone)
            else ("readout_text.",)
        )
        return {k: v.detach().contiguous() for k, v in self.state_dict().items() if not k.startswith(skip)}

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """Whole policy, written atomically: policy_config.json, policy.safetensors, readout_text/,
        and for Robot-DIFT backbone/ (the deployable backbone folder)."""
        path = Path(path)
        with atomic_dir(path) as tmp:
            if isinstance(self.backbone, RobotDiftBackbone):
                self.backbone.save_pretrained(tmp / "backbone")
            self.readout_text.text_model.save_pretrained(tmp / "readout_text" / "text_encoder")
            self.readout_text.tokenizer.save_pretrained(tmp / "readout_text" / "tokenizer")
            save_file(self._own_state(), str(tmp / POLICY_WEIGHTS))
            config = self.config.to_dict()
            config.update(
                backbone_dir=None, sd_source=None, clip_text_source=None
            )  # resolved to the subfolders
            (tmp / POLICY_CONFIG).write_text(json.dumps(config, indent=2))
        return path

    def save_backbone(self, path: str | os.PathLike) -> Path:
        """The deployable Robot-DIFT backbone: Student (+ VAE, text encoder) and this S2-FPN; no Teacher/heads."""
        return self.backbone.save_pretrained(path, fpn=self.fpn, fpn_config=asdict(self.config.fpn))

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, **config_overrides) -> RobotDiftPolicy:
        path = Path(path)
        for name in (POLICY_CONFIG, POLICY_WEIGHTS, "readout_text"):
            if not (path / name).exists():
                raise FileNotFoundError(f"{str(path)!r} is not a saved Robot-DIFT policy: missing {name}")
        data = json.loads((path / POLICY_CONFIG).read_text())
        data.update(config_overrides)
        config = PolicyConfig.from_dict(data)
        if config.encoder == "robot_dift":
            if not (path / "backbone").is_dir():
                raise FileNotFoundError(f"{str(path)!r} is not a saved Robot-DIFT policy: missing backbone/")
            backbone, _, _ = RobotDiftBackbone.from_pretrained(path / "backbone")
        else:
            backbone = None  # built from the config; its weights are in policy.safetensors
        readout_text = CachedTextEncoder(*load_clip_text(path / "readout_text"))
        policy = cls(config, backbone=backbone, readout_text=readout_text)
        missing, unexpected = policy.load_state_dict(load_file(str(path / POLICY_WEIGHTS)), strict=False)
        frozen_parts = (
            ("backbone.", "readout_text.") if config.encoder == "robot_dift" else ("readout_text.",)
        )
        missing = [k for k in missing if not k.startswith(frozen_parts)]
        if missing or unexpected:
            raise ValueError(
                f"{path / POLICY_WEIGHTS}: missing tensors {missing[:5]}, unexpected {unexpected[:5]}"
            )
        return policy.eval()
