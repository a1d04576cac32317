"""On-disk caches of frozen-model outputs, keyed by the model and the preprocessing that made them.

Every stage keeps the VAE and the text encoder frozen, and on a CPU one VAE encode costs as much as
a U-Net pass (docs/facts.md sections 5-6), so latents are computed once per frame and text embeddings
once per instruction. Frozen Student feature maps for Stage II can be cached the same way.

A cache directory is named by a hash of (dataset fingerprint, model fingerprint, preprocessing
dict, cache format): another dataset version, one changed weight or another image size gives
another directory, so stale entries are never read. Each directory carries a readable
`manifest.json` of what went into its key.

    cache = FrameFeatureCache.for_reader("cache/", reader, vae, {"image_size": 64, "latent": "mode*0.18215"})
    cache.build(reader, encode_fn, cameras=("corner", "gripperPOV"), batch_size=32)
    latents = cache.get("corner", episode=3, frame_indices=[10, 11])  # (2, 4, 8, 8)

Layout: <root>/frames-<key>/<camera>/episode_<i:06d>.safetensors (tensor "features" (T, ...), or
one tensor per map name), <root>/text-<key>/<sha256(instruction)[:32]>.safetensors. Files are
written to a temporary name and renamed, so an interrupted build leaves only whole files and
resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from torch import nn
from tqdm.auto import tqdm

from robot_dift.data.base import DatasetFormatError, EpisodeReader, as_frame_indices, hash_json
from robot_dift.io_utils import save_safetensors_atomic, write_text_atomic

CACHE_FORMAT = 1
TENSOR_KEY = "features"  # safetensors key when the encoder returns a single tensor
Features = torch.Tensor | dict[str, torch.Tensor]

_UNSTABLE_CONFIG_KEYS = ("transformers_version",)  # differ between installs, not between models


def _config_dict(module: nn.Module) -> object:
    config = getattr(module, "config", None)
    if config is None:
        return None
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    elif isinstance(config, Mapping):
        config = dict(config)
    else:
        return repr(config)
    return {k: v for k, v in config.items() if not k.startswith("_") and k not in _UNSTABLE_CONFIG_KEYS}


def model_fingerprint(module: nn.Module, extra: Mapping | None = None) -> str:
    """Hash of a module's class, config (diffusers / transformers `.config`, minus path and
    version fields) and the bytes, dtypes and shapes of all its parameters and buffers.

    Any changed weight, dtype cast or config field changes it; reloading the same weights from
    another path does not. `extra` adds anything else that changes outputs (e.g. a scaling factor).
    Costs one pass over the weights (~0.3 s for the SD2.1 VAE on this CPU).
    """
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{type(module).__module__}.{type(module).__qualname__}".encode())
    h.update(json.dumps(_config_dict(module), sort_keys=True, default=str).encode())
    h.update(json.dumps(dict(extra or {}), sort_keys=True, default=str).encode())
    tensors = [("p:" + n, t) for n, t in module.named_parameters()] + [
        ("b:" + n, t) for n, t in module.named_buffers()
    ]
    for name, t in sorted(tensors, key=lambda nt: nt[0]):
        t = t.detach()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        h.update(t.cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()


def _save_atomic(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]) -> None:
    cpu = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    save_safetensors_atomic(cpu, path, metadata, fsync=False)  # one file per entry: no fsync each


def _load(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # SafetensorError, OSError on truncated files
        raise DatasetFormatError(
            f"{path}: unreadable cache file (corrupt or truncated; delete it and rebuild): {err}"
        ) from err
    return tensors, metadata


def _read_metadata(path: Path) -> dict[str, str] | None:
    """The file's metadata, or None when it is unreadable."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except Exception:
        return None


def _unpack(tensors: dict[str, torch.Tensor]) -> Features:
    return tensors[TENSOR_KEY] if list(tensors) == [TENSOR_KEY] else tensors


def _as_dict(out: Features, n: int, where: str) -> dict[str, torch.Tensor]:
    d = {TENSOR_KEY: out} if isinstance(out, torch.Tensor) else dict(out)
    for k, v in d.items():
        if not isinstance(v, torch.Tensor) or v.shape[:1] != (n,):
            shape = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise ValueError(
                f"{where}: encoder output {k!r} must be a tensor with leading dim {n}, got {shape}"
            )
    return d


class _Manifested:
    """A key directory with a manifest.json describing what went into its key."""

    kind = ""

    def __init__(self, root: str | os.PathLike, key_fields: dict) -> None:
        self.root = Path(root)
        self.key_fields = {"format": CACHE_FORMAT, "kind": self.kind, **key_fields}
        self.key = hash_json(self.key_fields)
        self.directory = self.root / f"{self.kind}-{self.key}"

    def _write_manifest(self) -> None:
        path = self.directory / "manifest.json"
        if path.exists():
            return
        text = json.dumps(self.key_fields, indent=2, sort_keys=True, default=str)
        write_text_atomic(path, text, fsync=False)


class FrameFeatureCache(_Manifested):
    """Per-frame outputs of a frozen image model (VAE latents, Student maps), per camera and episode.

    Args:
        root: folder holding cache directories (one per key).
        dataset_fingerprint: `reader.fingerprint` of the dataset the frames come from.
        model_fingerprint: `model_fingerprint(encoder)` of the model that encodes them.
        preprocess: everything else that changes the output (image size, resize filter, flip,
            latent scaling, dtype...). JSON-serialisable.
        max_episodes_in_memory: how many loaded episode files `get` keeps (LRU); `preload` lifts it.
    """

    kind = "frames"

    def __init__(
        self,
        root: str | os.PathLike,
        dataset_fingerprint: str,
        model_fingerprint: str,
        preprocess: Mapping,
        max_episodes_in_memory: int = 64,
    ) -> None:
        super().__init__(
            root, {"dataset": dataset_fingerprint, "model": model_fingerprint, "preprocess": dict(preprocess)}
        )
        self.dataset_fingerprint = dataset_fingerprint
        self.model_fingerprint = model_fingerprint
        self.preprocess = dict(preprocess)
        self.max_episodes_in_memory = max_episodes_in_memory
        self._memory: OrderedDict[tuple[str, int], Features] = OrderedDict()
        self._pinned = False

    @classmethod
    def for_reader(
        cls, root: str | os.PathLike, reader: EpisodeReader, model: nn.Module, preprocess: Mapping, **kwargs
    ) -> FrameFeatureCache:
        return cls(root, reader.fingerprint, model_fingerprint(model), preprocess, **kwargs)

    def path(self, camera: str, episode: int) -> Path:
        return self.directory / camera / f"episode_{int(episode):06d}.safetensors"

    def _valid(self, camera: str, episode: int, length: int) -> bool:
        path = self.path(camera, episode)
        if not path.exists():
            return False
        meta = _read_metadata(path)
        if meta is None or meta.get("num_frames") != str(length):
            warnings.warn(
                f"{path}: unreadable or wrong length (expected {length} frames); it will be re-encoded",
                stacklevel=3,
            )
            return False
        return True

    def missing(
        self,
        reader: EpisodeReader,
        cameras: Sequence[str] | None = None,
        episodes: Sequence[int] | None = None,
    ) -> list[tuple[str, int]]:
        """(camera, episode) pairs not yet cached (or cached with another length)."""
        cameras = tuple(cameras or reader.camera_keys)
        episodes = range(reader.num_episodes) if episodes is None else episodes
        return [(c, e) for c in cameras for e in episodes if not self._valid(c, e, reader.episode_length(e))]

    @torch.no_grad()
    def build(
        self,
        reader: EpisodeReader,
        encode_fn: Callable[[np.ndarray], Features],
        cameras: Sequence[str] | None = None,
        batch_size: int = 32,
        progress: bool = True,
        episodes: Sequence[int] | None = None,
    ) -> int:
        """Encode every not-yet-cached frame once; returns the number of frames encoded.

        encode_fn: (n, h, w, 3) uint8 RGB frames as read from the dataset -> (n, ...) tensor or a
        dict of (n, ...) tensors; it does its own preprocessing, which `preprocess` must describe.
        Resumable: episodes already on disk are skipped.
        """
        if reader.fingerprint != self.dataset_fingerprint:
            raise ValueError(
                f"cache {self.directory} is keyed to dataset {self.dataset_fingerprint!r}, "
                f"but the reader is {reader.fingerprint!r}"
            )
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        cameras = tuple(cameras or reader.camera_keys)
        for cam in cameras:
            reader.check_camera(cam)
        todo = self.missing(reader, cameras, episodes)
        self._write_manifest()
        total = sum(reader.episode_length(e) for _, e in todo)
        encoded = 0
        with tqdm(
            total=total, desc=f"encoding frames -> {self.directory.name}", unit="frame", disable=not progress
        ) as bar:
            for cam, e in todo:
                frames = reader.read_images(e, cam)  # (T, h, w, 3)
                parts: list[dict[str, torch.Tensor]] = []
                for b in range(0, len(frames), batch_size):
                    chunk = frames[b : b + batch_size]
                    parts.append(_as_dict(encode_fn(chunk), len(chunk), f"camera {cam!r} episode {e}"))
                    bar.update(len(chunk))
                tensors = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}  # (T, ...)
                meta = {"num_frames": str(len(frames)), "camera": cam, "episode": str(e)}
                _save_atomic(tensors, self.path(cam, e), meta)
                encoded += len(frames)
        return encoded

    def load(self, camera: str, episode: int) -> Features:
        """All frames of one (camera, episode): (T, ...) tensor, or a dict of them."""
        key = (camera, int(episode))
        if key in self._memory:
            self._memory.move_to_end(key)
            return self._memory[key]
        path = self.path(camera, episode)
        if not path.exists():
            raise KeyError(
                f"{path}: not cached (camera {camera!r}, episode {episode}); run FrameFeatureCache.build"
            )
        tensors, _ = _load(path)
        value = _unpack(tensors)
        self._memory[key] = value
        if not self._pinned and len(self._memory) > self.max_episodes_in_memory:
            self._memory.popitem(last=False)
        return value

    def get(self, camera: str, episode: int, frame_indices: Sequence[int] | np.ndarray) -> Features:
        """(n, ...) features of the given frames (tensor, or dict of tensors)."""
        value = self.load(camera, episode)
        length = len(value) if isinstance(value, torch.Tensor) else len(next(iter(value.values())))
        idx = torch.from_numpy(as_frame_indices(frame_indices, length, str(self.path(camera, episode))))
        if isinstance(value, torch.Tensor):
            return value[idx]
        return {k: v[idx] for k, v in value.items()}

    def preload(self, cameras: Sequence[str], episodes: Sequence[int]) -> None:
        """Keep every listed (camera, episode) in memory (no LRU eviction afterwards)."""
        self._pinned = True
        for cam in cameras:
            for e in episodes:
                self.load(cam, e)


class TextEmbeddingCache(_Manifested):
    """Text-encoder outputs per instruction string, keyed by the text model's fingerprint.

    Args:
        root: folder holding cache directories.
        text_model_fingerprint: `model_fingerprint(text_encoder, extra={"tokenizer": ...})`.
        preprocess: tokenisation settings (max length, padding, which hidden state...).
    """

    kind = "text"

    def __init__(
        self, root: str | os.PathLike, text_model_fingerprint: str, preprocess: Mapping | None = None
    ) -> None:
        super().__init__(root, {"model": text_model_fingerprint, "preprocess": dict(preprocess or {})})
        self.model_fingerprint = text_model_fingerprint
        self._memory: dict[str, Features] = {}

    @staticmethod
    def _name(instruction: str) -> str:
        return hashlib.sha256(instruction.encode("utf-8")).hexdigest()[:32]

    def path(self, instruction: str) -> Path:
        return self.directory / f"{self._name(instruction)}.safetensors"

    def __contains__(self, instruction: str) -> bool:
        return instruction in self._memory or self.path(instruction).exists()

    @torch.no_grad()
    def build(
        self,
        instructions: Sequence[str],
        encode_fn: Callable[[list[str]], Features],
        batch_size: int = 16,
        progress: bool = False,
    ) -> int:
        """Encode the instructions not yet cached (each distinct string once); returns how many."""
        if isinstance(instructions, str):
            raise ValueError("instructions must be a sequence of strings, not one string")
        todo = [s for s in dict.fromkeys(instructions) if s not in self]
        self._write_manifest()
        for b in tqdm(range(0, len(todo), batch_size), desc="encoding instructions", disable=not progress):
            chunk = todo[b : b + batch_size]
            out = _as_dict(encode_fn(list(chunk)), len(chunk), "text encoder")
            for j, text in enumerate(chunk):
                _save_atomic({k: v[j] for k, v in out.items()}, self.path(text), {"instruction": text})
        return len(todo)

    def get(self, instruction: str) -> Features:
        """The cached embedding of one instruction, e.g. (77, 1024) hidden states."""
        if instruction in self._memory:
            return self._memory[instruction]
        path = self.path(instruction)
        if not path.exists():
            raise KeyError(
                f"instruction {instruction!r} not in text cache {self.directory}; run TextEmbeddingCache.build"
            )
        tensors, meta = _load(path)
        if meta.get("instruction") != instruction:
            raise DatasetFormatError(f"{path}: holds {meta.get('instruction')!r}, not {instruction!r}")
        value = _unpack(tensors)
        self._memory[instruction] = value
        return value

    def get_batch(self, instructions: Sequence[str]) -> Features:
        """Stacked embeddings of a batch's TASK list: (B, ...) tensor or dict of them."""
        values = [self.get(s) for s in instructions]
        if isinstance(values[0], torch.Tensor):
            return torch.stack(values)
        return {k: torch.stack([v[k] for v in values]) for k in values[0]}
