"""The visuomotor policy: any registry encoder -> readout (S2-FPN ...) -> language readout -> diffusion head.

    images (B, To, V, 3, h, w) uint8 --preprocess--> (B To V, 3, S, S) in [0, 1], S = encoder.input_size
    encoder             -> {us3, us6, us8} (or DINO layers, ...)   one pass, all views and frames batched
    S2-FPN / readout    -> M_v (B To V, C, H, W)
    language readout (+ CLIP text of the instruction) -> e (B To, E); max over the V views inside
    global_cond = [e_1 .. e_To (, state_1 .. state_To)]   (B, To E (+ To Ds))
    head: DDIM over (B, H, Da) normalised actions -> unnormalised; executed = [To-1, To-1+Ta)

The encoder is whatever `PolicyConfig.encoder` names in the registry (robot_dift.encoders): the
policy holds no encoder-specific code, so a controlled swap changes one config field. With the
Robot-DIFT Student this is the paper's policy; with DINOv2 + S2-FPN it is Table 2b's control.

Paper symbols -> code: To = n_obs_steps, H = horizon, Ta = n_action_steps (Table S1: 2 / 16 / 8).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from safetensors.torch import load_file, save_file
from torch import nn

from robot_dift.backbone.sd import load_clip_text
from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.config import Config, set_frozen
from robot_dift.constants import (
    ACTION,
    ACTION_IS_PAD,
    EVAL_PREFERS,
    OBS_FEATURES,
    OBS_IMAGES,
    OBS_LATENTS,
    OBS_STATE,
    TASK,
)
from robot_dift.data.stats import MinMaxNormalizer
from robot_dift.encoders import Encoder, EncoderConfig, EncoderOutput, build_encoder, get_spec
from robot_dift.encoders.base import read_encoder_json
from robot_dift.hub import resolve_source
from robot_dift.io_utils import atomic_dir, write_json_atomic
from robot_dift.policy.head import DiffusionActionHead, HeadConfig
from robot_dift.policy.history import Frame, ObservationHistory
from robot_dift.policy.inference import prepare_for_inference
from robot_dift.readout.build import READOUT_KINDS, build_readout, effective_fpn
from robot_dift.readout.language import ReadoutConfig
from robot_dift.readout.s2fpn import S2FPN, FPNConfig
from robot_dift.rng import STREAM_ACTION_NOISE, STREAM_ACTION_TIMESTEP, STREAM_ENCODER_NOISE, KeyedRandom

POLICY_CONFIG = "policy_config.json"
POLICY_WEIGHTS = "policy.safetensors"
ENCODER_DIR = "encoder"  # the policy's encoder, as its own export folder
READOUT_TEXT_DIR = "readout_text"
FPN_FILE = "fpn"  # <export>/fpn.safetensors: the S2-FPN a Stage I export carries
_EPS = 1e-8  # a data range at most this wide is a constant dimension (normalises to 0, restores exactly)
Generators = torch.Generator | Sequence[torch.Generator] | None


@dataclass(frozen=True)
class PolicyConfig(Config):
    encoder: EncoderConfig
    clip_text_source: str  # the readout's frozen CLIP text tower (hub id or folder)
    readout_kind: str = "s2fpn"  # s2fpn | concat | single | native (robot_dift.readout.build)
    fpn: FPNConfig = field(default_factory=FPNConfig)  # defaults: the paper's widths (Table S1)
    readout: ReadoutConfig = field(default_factory=ReadoutConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    camera_names: tuple[str, ...] = ("corner", "gripperPOV")
    image_size: int = 256  # side of the square frames the policy is given (render / camera size)
    n_obs_steps: int = 2  # To
    horizon: int = 16  # H
    n_action_steps: int = 8  # Ta
    action_dim: int = 4  # Da
    use_state: bool = False  # proprioception (off in the paper's preset)
    state_dim: int = 0
    freeze_encoder: bool = False  # Stage II: frozen (unless the encoder trains from scratch)
    init_fpn_from_export: bool = True  # start S2-FPN from the encoder export's (when it carries one)

    def __post_init__(self):
        set_frozen(self, "camera_names", tuple(self.camera_names))
        spec = get_spec(self.encoder.name)
        if self.readout_kind not in READOUT_KINDS:
            raise ValueError(f"readout_kind={self.readout_kind!r}; allowed: {', '.join(READOUT_KINDS)}")
        if self.readout_kind not in spec.readouts:
            raise ValueError(
                f"encoder {spec.name!r} cannot feed readout {self.readout_kind!r}; it supports {', '.join(spec.readouts)}"
            )
        if not self.camera_names or len(set(self.camera_names)) != len(self.camera_names):
            raise ValueError(f"camera_names={self.camera_names} must be non-empty and distinct")
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError(
                f"need n_obs_steps >= 1 and n_action_steps >= 1; got {self.n_obs_steps=}, {self.n_action_steps=}"
            )
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"executed slice [To-1, To-1+Ta) = [{self.n_obs_steps - 1}, "
                f"{self.n_obs_steps - 1 + self.n_action_steps}) exceeds {self.horizon=}"
            )
        if self.state_dim < 0:
            raise ValueError(f"{self.state_dim=} must be >= 0 (0 with use_state: the training data decides)")
        if self.action_dim <= 0:
            raise ValueError(f"{self.action_dim=} must be > 0")
        if self.image_size < 8:
            raise ValueError(f"{self.image_size=} must be >= 8")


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


def _draw(shape: tuple[int, ...], generator: Generators, device: torch.device) -> torch.Tensor:
    """Noise (N, ...) from one generator, or one generator per row (len N), drawn on the CPU if they are."""
    if isinstance(generator, Sequence) and not isinstance(generator, torch.Generator):
        if len(generator) != shape[0]:
            raise ValueError(f"got {len(generator)} generators for {shape[0]} rows")
        return torch.stack([torch.randn(shape[1:], generator=g, device=g.device) for g in generator]).to(
            device
        )
    gen_device = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gen_device).to(device)


class RobotDiftPolicy(nn.Module):
    """Implements `robot_dift.policy.interface.VisuomotorPolicy` for any registry encoder."""

    def __init__(
        self,
        config: PolicyConfig,
        encoder: Encoder | None = None,
        readout_text: CachedTextEncoder | None = None,
    ):
        super().__init__()
        if config.use_state and config.state_dim <= 0:
            raise ValueError(f"use_state=True needs state_dim > 0; got state_dim={config.state_dim}")
        self.spec = get_spec(config.encoder.name)
        self.encoder = encoder if encoder is not None else build_encoder(config.encoder)
        if config.freeze_encoder:
            self.encoder.freeze()
        if readout_text is None:
            readout_text = CachedTextEncoder(
                *load_clip_text(resolve_source(config.clip_text_source, "readout text"))
            )
        self.readout_text = readout_text
        fpn = effective_fpn(config.readout_kind, config.fpn, self.encoder.native_map)
        self.config = config = config.replace(fpn=fpn)  # what is built is what is recorded
        self.fpn, self.readout = build_readout(
            config.readout_kind,
            fpn,
            config.readout,
            self.encoder.map_channels(),
            self.encoder.native_map,
            self.spec.native,
            len(config.camera_names),
            readout_text.dim,
        )
        if config.init_fpn_from_export and isinstance(self.fpn, S2FPN):
            self._init_fpn_from_export()
        cond_dim = config.n_obs_steps * (self.readout.out_dim + (config.state_dim if config.use_state else 0))
        self.head = DiffusionActionHead(config.head, config.action_dim, config.horizon, cond_dim)
        # min/max -> [-1, 1], stored with the checkpoint; set from the training data by set_normalization
        self.action_norm = MinMaxNormalizer(
            -torch.ones(config.action_dim), torch.ones(config.action_dim), _EPS
        )
        ds = max(config.state_dim, 1)
        self.state_norm = MinMaxNormalizer(-torch.ones(ds), torch.ones(ds), _EPS)

    def _init_fpn_from_export(self) -> None:
        """Stage II: S2-FPN continues from the one a Stage I export carries (same config required)."""
        source = self.config.encoder.source
        if source is None or not Path(source).is_dir():
            return
        record = read_encoder_json(source)
        file = Path(source) / f"{FPN_FILE}.safetensors"
        if record is None or not file.is_file() or not record.get("fpn"):
            return
        exported = FPNConfig.from_dict(record["fpn"])
        if exported != self.config.fpn:
            raise ValueError(
                f"the export {source} carries an S2-FPN built as {exported}, but this policy builds "
                f"{self.config.fpn}; match it or start a fresh S2-FPN (init_fpn_from_export=False, --fresh-fpn)"
            )
        self.fpn.load_state_dict(load_file(str(file)))

    # -- protocol attributes ----------------------------------------------------------------------
    n_obs_steps = property(lambda self: self.config.n_obs_steps)
    horizon = property(lambda self: self.config.horizon)
    n_action_steps = property(lambda self: self.config.n_action_steps)
    action_dim = property(lambda self: self.config.action_dim)
    camera_names = property(lambda self: self.config.camera_names)
    image_size = property(lambda self: self.config.image_size)
    use_state = property(lambda self: self.config.use_state)
    state_dim = property(lambda self: self.config.state_dim if self.config.use_state else 0)
    # what closed-loop evaluation gives it, as its encoder's registry entry declares: observation keys
    # its state takes after the proprioception (oracle-state: "object_state"), and whether it reads frames
    state_obs = property(lambda self: get_spec(self.config.encoder.name).state_obs)
    uses_frames = property(lambda self: get_spec(self.config.encoder.name).uses_frames)

    @property
    def name(self) -> str:
        readout = "" if self.config.readout_kind == "s2fpn" else f" [{self.config.readout_kind}]"
        return f"{self.spec.label(self.config.encoder)}{readout}"

    def reset(self) -> None:
        """No per-episode state: the observation history is passed in each batch."""

    def prepare_for_eval(self, dtype: str = "auto") -> RobotDiftPolicy:
        """The deployed path closed-loop evaluation runs (`EvalPreparable`): cast once at `dtype`
        ("auto": evaluation's preference, fp32, where native), SDPA attention, eval, no gradients."""
        return prepare_for_inference(self, dtype, prefer=EVAL_PREFERS)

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
            missing = [m for m in self.read_maps if m not in frames]
            if missing:
                raise KeyError(f"{OBS_FEATURES} lacks the maps {missing} this policy's readout reads")
            frames = frames[self.read_maps[0]]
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

    @property
    def read_maps(self) -> tuple[str, ...]:
        """The encoder maps the readout reads (what a frozen-encoder feature cache must hold)."""
        return tuple(self.config.fpn.maps)

    @torch.no_grad()
    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 frames (..., 3, h, w) -> the encoder's model inputs (..., *) (e.g. VAE latents): the
        frozen input stage, cached per frame in training when the encoder says it is worth it."""
        lead = images.shape[:-3]
        x = preprocess_images(images.to(self.device), self.encoder.input_size).flatten(0, -4)
        z = self.encoder.encode_inputs(x)
        return z.reshape(*lead, *z.shape[1:])

    def _encoder_noise(
        self, x: torch.Tensor, n_frames: int, rng: KeyedRandom | None, generator: Generators
    ) -> torch.Tensor | None:
        shape = self.encoder.noise_shape(x) if self.encoder.stochastic else None
        if shape is None:
            return None
        if rng is not None:  # training: keyed per image of each sample
            return rng.expand(x.shape[0] // len(rng)).randn(shape[1:], STREAM_ENCODER_NOISE)
        per_frame = x.shape[0] // n_frames
        if isinstance(generator, Sequence) and not isinstance(generator, torch.Generator):  # one per frame
            noise = _draw((n_frames, per_frame, *shape[1:]), list(generator), x.device)
            return noise.flatten(0, 1)
        return _draw(shape, generator, x.device)

    def encode_frames(
        self,
        frames: torch.Tensor | Mapping[str, torch.Tensor],
        tasks: list[str],
        inputs: bool = False,
        extra_maps: tuple[str, ...] = (),
        rng: KeyedRandom | None = None,
        generator: Generators = None,
    ) -> tuple[torch.Tensor, EncoderOutput]:
        """Per-frame observation embedding: frames (N, V, 3, h, w) uint8 (or the encoder's cached
        inputs (N, V, ...) with `inputs=True`, or cached maps {name: (N, V, C, H, W)}) and N
        instructions -> (e (N, E), the encoder's output).

        All N*V images go through the encoder in one batched pass; the readout maxes over views. A
        stochastic encoder's noise is keyed by `rng` (training: one key per image of each sample) or
        drawn from `generator` (one, or one per frame).
        """
        precomputed = isinstance(frames, Mapping)  # cached frozen-encoder maps {name: (N, V, C, H, W)}
        n, v = (next(iter(frames.values())) if precomputed else frames).shape[:2]
        device = self.device
        texts = [task for task in tasks for _ in range(v)]  # caption per image
        maps = tuple(dict.fromkeys((*self.read_maps, *extra_maps)))
        if precomputed:
            out = EncoderOutput(
                {k: frames[k].to(device).flatten(0, 1).float() for k in maps}
            )  # (N V, C, H, W)
        else:
            if inputs:
                x = frames.to(device).flatten(0, 1).float()  # (N V, ...)
            else:
                x = self.encoder.encode_inputs(
                    preprocess_images(frames.to(device), self.encoder.input_size).flatten(0, 1)
                )
            noise = self._encoder_noise(x, n, rng, generator)
            out = self.encoder.forward_inputs(x, texts, maps, noise)
        fused = rearrange(self.fpn(out.maps), "(n v) c h w -> n v c h w", v=v)  # M_v
        text_tokens = self.readout_text(list(tasks)).to(device, fused.dtype)  # (N, N_l, C_l), cached
        return self.readout(fused, text_tokens), out  # (N, E)

    def encode_obs(
        self,
        obs: Mapping[str, Any],
        return_features: bool = False,
        extra_maps: tuple[str, ...] = (),
        rng: KeyedRandom | None = None,
        generator: Generators = None,
    ):
        """Observation batch -> global conditioning (B, To*E (+ To*Ds)).

        Uses OBS_FEATURES (cached maps) or OBS_LATENTS (cached encoder inputs) when present, else
        OBS_IMAGES. With `return_features`, also returns the encoder output of the one pass over all
        B*To*V images (so Stage I aligns exactly the maps the policy used).
        """
        b, t, v = self._check_obs(obs)
        if OBS_FEATURES in obs:
            frames = {k: m.flatten(0, 1) for k, m in obs[OBS_FEATURES].items()}  # {name: (B To, V, C, H, W)}
        else:
            frames = obs[OBS_LATENTS if OBS_LATENTS in obs else OBS_IMAGES].flatten(0, 1)  # (B To, V, ...)
        tasks = [task for task in obs[TASK] for _ in range(t)]
        if isinstance(generator, Sequence) and not isinstance(generator, torch.Generator):
            generator = [g for g in generator for _ in range(t)]  # one per row -> one per frame
        emb, features = self.encode_frames(
            frames,
            tasks,
            inputs=OBS_LATENTS in obs,
            extra_maps=extra_maps,
            rng=rng.expand(t) if rng is not None else None,
            generator=generator,
        )  # (B To, E)
        state = None
        if self.use_state:
            state = obs[OBS_STATE].to(emb.device).float()  # (B, To, Ds)
            if state.shape != (b, t, self.config.state_dim):
                raise ValueError(
                    f"{OBS_STATE} must be (B={b}, To={t}, Ds={self.config.state_dim}); got {tuple(state.shape)}"
                )
            if state.device.type != "meta" and not torch.isfinite(state).all():
                raise ValueError(f"{OBS_STATE} must be finite")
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
        rng: KeyedRandom | None = None,
        generator: torch.Generator | None = None,
        extra_maps: tuple[str, ...] = (),
    ) -> tuple[torch.Tensor, EncoderOutput]:
        """L_policy (epsilon MSE on normalised actions) and the encoder output (for Stage I alignment).

        `rng` (KeyedRandom over the batch's samples) keys every draw - the action noise and diffusion
        step of each of the k noise samples per observation, and a stochastic encoder's noise - so the
        loss does not depend on how a global batch is split; without it they come from `generator`.
        """
        if ACTION not in batch:
            raise KeyError(f"training batch lacks {ACTION!r}")
        cond, features = self.encode_obs(batch, True, extra_maps, rng=rng, generator=generator)
        actions = self.normalize_actions(batch[ACTION].to(cond.device).float())  # (B, H, Da)
        if actions.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"{ACTION} must be (B, H={self.horizon}, Da={self.action_dim}); got {tuple(actions.shape)}"
            )
        noise = timesteps = None
        if rng is not None:
            draws = rng.expand(self.head.config.noise_samples_per_obs)  # k noise draws per observation
            noise = draws.randn((self.horizon, self.action_dim), STREAM_ACTION_NOISE)
            timesteps = draws.randint(0, self.head.config.num_train_timesteps, STREAM_ACTION_TIMESTEP)
        pad = batch.get(ACTION_IS_PAD)
        pad = pad.to(cond.device) if pad is not None else None
        return self.head.loss(cond, actions, pad, generator, noise, timesteps), features

    @torch.no_grad()
    def predict_trajectory(self, obs: Mapping[str, Any], generator: Generators = None) -> torch.Tensor:
        """(B, H, Da) raw actions. `generator`: one, or one per batch row (rows then independent)."""
        cond = self.encode_obs(obs, generator=generator)
        return self.unnormalize_actions(self.head.sample(cond, generator))

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any], generator: Generators = None) -> torch.Tensor:
        """(B, Ta, Da): predicted indices To-1 .. To-1+Ta-1, as Diffusion Policy executes them."""
        start = self.n_obs_steps - 1
        return self.predict_trajectory(obs, generator)[:, start : start + self.n_action_steps]

    # -- planning from episode histories (evaluation, serving) -----------------------------------
    @torch.inference_mode()
    def embed_histories(
        self, histories: Sequence[ObservationHistory], tasks: Sequence[str], generator: Generators = None
    ) -> tuple[torch.Tensor, int]:
        """Per-frame embeddings (B, To, E) of B histories, conditioned on each row's instruction, and
        how many frames had to be embedded now: frames embedded by an earlier plan (for the same
        instruction) are reused, and all new frames of all rows go through the encoder in one pass."""
        windows = [h.window for h in histories]
        per_row = isinstance(generator, Sequence) and not isinstance(generator, torch.Generator)
        todo: dict[tuple[int, str], tuple[Frame, str, Any]] = {}
        for row, (window, task) in enumerate(zip(windows, tasks, strict=True)):
            for frame in window:
                if task not in frame.embeddings:
                    todo.setdefault(
                        (id(frame), task), (frame, task, generator[row] if per_row else generator)
                    )
        if todo:
            frames, frame_tasks, gens = zip(*todo.values(), strict=True)
            emb, _ = self.encode_frames(
                torch.stack([f.images for f in frames]),
                list(frame_tasks),
                generator=list(gens) if per_row else generator,
            )  # (M, E)
            for frame, task, e in zip(frames, frame_tasks, emb, strict=True):
                frame.embeddings[task] = e
        emb = torch.stack(
            [torch.stack([f.embeddings[t] for f in w]) for w, t in zip(windows, tasks, strict=True)]
        )
        return emb, len(todo)  # (B, To, E)

    def history_state(self, histories: Sequence[ObservationHistory]) -> torch.Tensor | None:
        """(B, To, Ds) raw proprioception of the histories' windows (None without proprioception)."""
        if not self.use_state:
            return None
        return torch.stack([torch.stack([f.state for f in h.window]) for h in histories]).to(self.device)

    @torch.inference_mode()
    def plan(
        self, histories: Sequence[ObservationHistory], tasks: Sequence[str], generator: Generators = None
    ) -> torch.Tensor:
        """(B, H, Da) raw actions: `predict_trajectory` of the collated histories, each frame embedded once."""
        emb, _ = self.embed_histories(histories, tasks, generator)
        cond = self.conditioning(emb, self.history_state(histories))
        return self.unnormalize_actions(self.head.sample(cond, generator))

    # -- persistence ------------------------------------------------------------------------------
    def _own_state(self) -> dict[str, torch.Tensor]:
        skip = ("encoder.", "readout_text.")  # saved as their own folders
        return {k: v.detach().contiguous() for k, v in self.state_dict().items() if not k.startswith(skip)}

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """The whole policy, written atomically: policy_config.json, policy.safetensors (readout, head,
        normalisation), encoder/ (the encoder's export folder) and readout_text/."""
        path = Path(path)
        with atomic_dir(path) as tmp:
            self.encoder.save_pretrained(tmp / ENCODER_DIR)
            self.readout_text.text_model.save_pretrained(tmp / READOUT_TEXT_DIR / "text_encoder")
            self.readout_text.tokenizer.save_pretrained(tmp / READOUT_TEXT_DIR / "tokenizer")
            save_file(self._own_state(), str(tmp / POLICY_WEIGHTS))
            config = self.config.replace(
                encoder=self.config.encoder.replace(source=ENCODER_DIR),
                clip_text_source=READOUT_TEXT_DIR,
                init_fpn_from_export=False,
            )
            write_json_atomic(tmp / POLICY_CONFIG, config.to_dict())
        return path

    def save_encoder_export(self, path: str | os.PathLike) -> Path:
        """The deployable backbone of a Stage I run: the encoder (no Teacher, no heads) and this S2-FPN."""
        if isinstance(self.fpn, S2FPN):
            return self.encoder.save_pretrained(
                path,
                extras={"fpn": self.config.fpn.to_dict(), "readout_kind": self.config.readout_kind},
                tensors={FPN_FILE: self.fpn.state_dict()},
            )
        return self.encoder.save_pretrained(path)

    @classmethod
    def from_pretrained(cls, source: str | os.PathLike, **config_overrides) -> RobotDiftPolicy:
        """A saved policy from a folder or a hub id (through huggingface_hub), in eval mode."""
        path = resolve_source(source, "policy")
        for name in (POLICY_CONFIG, POLICY_WEIGHTS, READOUT_TEXT_DIR, ENCODER_DIR):
            if not (path / name).exists():
                raise FileNotFoundError(f"{str(source)!r} is not a saved policy: missing {name}")
        data = json.loads((path / POLICY_CONFIG).read_text())
        data["encoder"] = {**data["encoder"], "source": str(path / ENCODER_DIR)}
        data["clip_text_source"] = str(path / READOUT_TEXT_DIR)
        data["init_fpn_from_export"] = False
        data.update(config_overrides)
        config = PolicyConfig.from_dict(data)
        policy = cls(config)
        missing, unexpected = policy.load_state_dict(load_file(str(path / POLICY_WEIGHTS)), strict=False)
        missing = [k for k in missing if not k.startswith(("encoder.", "readout_text."))]
        if missing or unexpected:
            raise ValueError(
                f"{path / POLICY_WEIGHTS}: missing tensors {missing[:5]}, unexpected {unexpected[:5]}"
            )
        return policy.eval()
