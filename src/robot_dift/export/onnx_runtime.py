"""`OnnxPolicy`: a saved Robot-DIFT policy run by ONNX Runtime (CPU), for evaluation and serving.

    robot-dift export-onnx --policy runs/stage2/policy --out runs/stage2/policy_onnx
    policy = load_onnx_policy("runs/stage2/policy_onnx", threads=1)   # OnnxPolicy.from_export
    actions = policy.predict_trajectory(obs, generator)        # (B, H, Da), as RobotDiftPolicy
    actions = plan_trajectories(policy, histories, tasks, generators)   # eval / serve: same call

It implements `robot_dift.policy.interface.VisuomotorPolicy` and `plan(histories, tasks,
generator)` like `RobotDiftPolicy`, reading the same saved policy's config, normalisation and text
encoders (torch, cached per instruction); the frame preprocessing is the policy's own
`preprocess_images`. Per frame: latents.onnx -> backbone.onnx; per plan: DDIM either in Python
around denoiser.onnx (`sampler="loop"`: any number of steps) or the unrolled sampler.onnx
(`sampler="unrolled"`: the exported step count). x_K is drawn from the generator exactly as
`DiffusionActionHead.sample` draws it, so with the same generator both paths plan the same
trajectory up to float error (tests: tiny preset, stated tolerance).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from diffusers import DDIMScheduler
from diffusers.utils.torch_utils import randn_tensor
from safetensors.torch import load_file
from torch import nn

from robot_dift.backbone.sd import load_clip_text
from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.constants import OBS_IMAGES, OBS_STATE, TASK
from robot_dift.data.stats import MinMaxNormalizer
from robot_dift.export.onnx import ort_session, read_manifest, require_onnx
from robot_dift.policy.history import Frame, ObservationHistory
from robot_dift.policy.policy import (
    ENCODER_DIR,
    POLICY_CONFIG,
    POLICY_WEIGHTS,
    READOUT_TEXT_DIR,
    preprocess_images,
)

Sampler = Literal["loop", "unrolled"]
Generators = torch.Generator | Sequence[torch.Generator] | None


class OnnxPolicy:
    """A `VisuomotorPolicy` over the ONNX graphs of `robot-dift export-onnx`."""

    def __init__(
        self,
        path: str | Path,
        config: Mapping[str, Any],
        action_norm: nn.Module,
        state_norm: nn.Module,
        text: nn.Module,
        readout_text: nn.Module,
        threads: int | None = None,
        sampler: Sampler = "unrolled",
    ):
        """`path`: the export-onnx folder; `config`: the saved policy's config (as a dict); the two
        MinMaxNormalizers and the two CachedTextEncoders (Student captions, readout text) of that policy."""
        require_onnx("OnnxPolicy (ONNX Runtime inference)")

        if sampler not in ("loop", "unrolled"):
            raise ValueError(f"sampler={sampler!r}; allowed: 'loop', 'unrolled'")
        self.path = Path(path)
        self.manifest = manifest = read_manifest(self.path)
        self.config = dict(config)
        self.action_norm, self.state_norm = action_norm, state_norm
        self.text, self.readout_text = text, readout_text
        self.text_conditioning = bool(self.config["encoder"].get("text_conditioning", True))
        self.input_size = int(manifest["input_size"])
        if manifest["views"] != len(self.camera_names):
            raise ValueError(
                f"{self.path} was exported for {manifest['views']} views; the policy has {self.camera_names}"
            )
        self.sampler = sampler
        graphs = manifest["graphs"]
        head = "sampler" if sampler == "unrolled" else "denoiser"
        missing = [g for g in ("latents", "backbone", head) if g not in graphs]
        if missing:
            raise FileNotFoundError(
                f"{self.path}: the export lacks {missing} (needed for sampler={sampler!r})"
            )
        names = [
            g for g in ("latents", "backbone", "sampler", "denoiser") if g in graphs
        ]  # both heads: small
        self.sessions = {g: ort_session(self.path / graphs[g]["file"], threads) for g in names}
        self.scheduler_config = manifest["scheduler"]
        self.num_inference_steps = int(manifest["num_inference_steps"])

    @classmethod
    def from_export(
        cls, path: str | Path, threads: int | None = None, sampler: Sampler = "unrolled"
    ) -> OnnxPolicy:
        """From an export-onnx folder; config, normalisation and text encoders from its source policy."""
        from transformers import AutoTokenizer, CLIPTextModel  # lazy: heavy dependency (transformers)

        require_onnx("OnnxPolicy (ONNX Runtime inference)")
        path = Path(path)
        manifest = read_manifest(path)
        if manifest.get("policy") is None:
            raise ValueError(
                f"{path} was exported from a live policy (no saved policy recorded): use from_policy"
            )
        policy_dir = (path / manifest["policy"]).resolve()
        if not (policy_dir / POLICY_CONFIG).is_file():
            policy_dir = Path(manifest["policy_abs"])
        if not (policy_dir / POLICY_CONFIG).is_file():
            raise FileNotFoundError(
                f"{path}: the source policy ({manifest['policy']} / {manifest['policy_abs']}) is gone; "
                "its config, normalisation and text encoders are read from it"
            )
        weights = load_file(str(policy_dir / POLICY_WEIGHTS))
        enc_dir = policy_dir / ENCODER_DIR
        text = CachedTextEncoder(
            AutoTokenizer.from_pretrained(enc_dir / "tokenizer"),
            CLIPTextModel.from_pretrained(enc_dir / "text_encoder"),
        )
        return cls(
            path,
            json.loads((policy_dir / POLICY_CONFIG).read_text()),
            MinMaxNormalizer.from_state_dict(weights, "action_norm."),
            MinMaxNormalizer.from_state_dict(weights, "state_norm."),
            text,
            CachedTextEncoder(*load_clip_text(policy_dir / READOUT_TEXT_DIR)),
            threads,
            sampler,
        )

    @classmethod
    def from_policy(cls, policy: nn.Module, path: str | Path, **kwargs: Any) -> OnnxPolicy:
        """Over a live RobotDiftPolicy's config, normalisation and text encoders (benchmarks, tests)."""
        return cls(
            path, policy.config.to_dict(), policy.action_norm, policy.state_norm, policy.encoder.text,
            policy.readout_text, **kwargs,
        )  # fmt: skip

    # -- protocol attributes ----------------------------------------------------------------------
    n_obs_steps = property(lambda self: int(self.config["n_obs_steps"]))
    horizon = property(lambda self: int(self.config["horizon"]))
    n_action_steps = property(lambda self: int(self.config["n_action_steps"]))
    action_dim = property(lambda self: int(self.config["action_dim"]))
    camera_names = property(lambda self: tuple(self.config["camera_names"]))
    image_size = property(lambda self: int(self.config["image_size"]))
    use_state = property(lambda self: bool(self.config["use_state"]))
    state_dim = property(lambda self: int(self.config["state_dim"]) if self.use_state else 0)
    device = torch.device("cpu")

    @property
    def name(self) -> str:
        return f"Robot-DIFT [onnx, {self.manifest['latent_encoder']} latents]"

    def reset(self) -> None:
        """No per-episode state."""

    def _run(self, graph: str, *inputs: torch.Tensor) -> torch.Tensor:
        session = self.sessions[graph]
        feeds = {
            i.name: np.ascontiguousarray(x.detach().cpu().numpy())
            for i, x in zip(session.get_inputs(), inputs, strict=True)
        }
        return torch.from_numpy(session.run(None, feeds)[0])

    # -- the pieces -------------------------------------------------------------------------------
    @torch.inference_mode()
    def encode_frames(self, frames: torch.Tensor, tasks: Sequence[str]) -> torch.Tensor:
        """frames (M, V, 3, h, w) uint8 + M instructions -> per-frame embeddings e (M, E)."""

        m, v = frames.shape[:2]
        if v != len(self.camera_names) or len(tasks) != m:
            raise ValueError(
                f"frames {tuple(frames.shape)} need V={len(self.camera_names)} and {m} tasks; got {len(tasks)}"
            )
        x = preprocess_images(frames, self.input_size).flatten(0, 1)  # (M V, 3, S, S) in [0, 1]
        z0 = self._run("latents", x)  # (M V, c, h, w)
        captions = list(tasks) if self.text_conditioning else [""] * m
        text_emb = self.text(captions).float()  # (M, L, D), cached per caption
        tokens = self.readout_text(list(tasks)).float()  # (M, N_l, C_l), cached
        return self._run("backbone", z0.reshape(m, v, *z0.shape[1:]), text_emb, tokens)  # (M, E)

    def conditioning(self, emb: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """(B, To, E) (+ raw state (B, To, Ds)) -> the head's conditioning (B, To E (+ To Ds))."""
        cond = [emb.flatten(1).float()]
        if self.use_state:
            if state is None:
                raise ValueError(f"this policy uses proprioception: pass the state (B, To, {self.state_dim})")
            cond.append(self.state_norm.normalize(state.float()).flatten(1))
        return torch.cat(cond, dim=-1)

    @torch.inference_mode()
    def sample(
        self, cond: torch.Tensor, generator: Generators = None, sampler: Sampler | None = None
    ) -> torch.Tensor:
        """DDIM from x_K ~ N(0, I) (drawn as DiffusionActionHead.sample draws it) -> (B, H, Da) in [-1, 1];
        `sampler` overrides the policy's ("loop" / "unrolled")."""
        sampler = sampler or self.sampler
        if (
            sampler not in ("loop", "unrolled")
            or ("sampler" if sampler == "unrolled" else "denoiser") not in self.sessions
        ):
            raise ValueError(f"sampler={sampler!r} is not available; this export has {sorted(self.sessions)}")
        b = cond.shape[0]
        if isinstance(generator, Sequence):
            generator = list(generator)
            if len(generator) != b:
                raise ValueError(f"got {len(generator)} generators for a batch of {b}; give one per row")
        x = randn_tensor(
            (b, self.horizon, self.action_dim), generator=generator, device=cond.device, dtype=cond.dtype
        )
        if sampler == "unrolled":
            return self._run("sampler", x, cond)
        scheduler = DDIMScheduler.from_config(self.scheduler_config)
        scheduler.set_timesteps(self.num_inference_steps)
        for t in scheduler.timesteps.tolist():
            eps = self._run("denoiser", x, torch.full((b,), int(t), dtype=torch.int64), cond)
            x = scheduler.step(eps, t, x).prev_sample
        return x

    # -- VisuomotorPolicy -------------------------------------------------------------------------
    @torch.inference_mode()
    def predict_trajectory(self, obs: Mapping[str, Any], generator: Generators = None) -> torch.Tensor:
        """(B, H, Da) raw actions from an observation batch (OBS_IMAGES (B, To, V, 3, h, w) uint8, TASK)."""
        images = obs[OBS_IMAGES]
        if images.ndim != 6 or images.shape[1] != self.n_obs_steps:
            raise ValueError(
                f"{OBS_IMAGES} must be (B, To={self.n_obs_steps}, V, 3, h, w); got {tuple(images.shape)}"
            )
        b, t = images.shape[:2]
        tasks = obs.get(TASK)
        if tasks is None or isinstance(tasks, str) or len(tasks) != b:
            raise ValueError(f"{TASK!r} must be a list of {b} instruction strings; got {tasks!r}")
        emb = self.encode_frames(
            images.flatten(0, 1), [task for task in tasks for _ in range(t)]
        )  # (B To, E)
        state = obs.get(OBS_STATE) if self.use_state else None
        cond = self.conditioning(emb.reshape(b, t, -1), state)
        return self.action_norm.unnormalize(self.sample(cond, generator))

    def predict_action_chunk(self, obs: Mapping[str, Any], generator: Generators = None) -> torch.Tensor:
        start = self.n_obs_steps - 1
        return self.predict_trajectory(obs, generator)[:, start : start + self.n_action_steps]

    # -- planning from episode histories (evaluation, serving) ------------------------------------
    @torch.inference_mode()
    def embed_histories(
        self, histories: Sequence[ObservationHistory], tasks: Sequence[str]
    ) -> tuple[torch.Tensor, int]:
        """(B, To, E) embeddings of B histories; frames embedded by an earlier plan are reused."""
        windows = [h.window for h in histories]
        todo: dict[tuple[int, str], tuple[Frame, str]] = {}
        for window, task in zip(windows, tasks, strict=True):
            for frame in window:
                if task not in frame.embeddings:
                    todo.setdefault((id(frame), task), (frame, task))
        if todo:
            frames, frame_tasks = zip(*todo.values(), strict=True)
            emb = self.encode_frames(torch.stack([f.images for f in frames]), list(frame_tasks))  # (M, E)
            for frame, task, e in zip(frames, frame_tasks, emb, strict=True):
                frame.embeddings[task] = e
        emb = torch.stack(
            [torch.stack([f.embeddings[t] for f in w]) for w, t in zip(windows, tasks, strict=True)]
        )
        return emb, len(todo)

    def history_state(self, histories: Sequence[ObservationHistory]) -> torch.Tensor | None:
        if not self.use_state:
            return None
        return torch.stack([torch.stack([f.state for f in h.window]) for h in histories])

    @torch.inference_mode()
    def plan(
        self, histories: Sequence[ObservationHistory], tasks: Sequence[str], generator: Generators = None
    ) -> torch.Tensor:
        """(B, H, Da) raw actions for B episode histories (what `plan_trajectories` calls)."""
        emb, _ = self.embed_histories(histories, tasks)
        cond = self.conditioning(emb, self.history_state(histories))
        return self.action_norm.unnormalize(self.sample(cond, generator))


def load_onnx_policy(
    path: str | Path, threads: int | None = None, sampler: Sampler = "unrolled"
) -> OnnxPolicy:
    """The ONNX Runtime policy of an `export-onnx` folder (what eval / serve call for `--runtime onnx`)."""
    return OnnxPolicy.from_export(path, threads, sampler)
