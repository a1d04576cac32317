"""The encoder interface every visual backbone of a controlled swap implements.

The policy (S2-FPN or another readout, the language readout, the diffusion head) only ever sees
this interface, so swapping Robot-DIFT for CLIP, DINOv2, raw DIFT or a ResNet changes nothing
downstream (Diffusion Policy's O(N + M) design). An encoder owns:

- its preprocessing: `input_size` (the square side it wants), normalisation, patch size;
- two stages: `encode_inputs` (images in [0, 1] -> model inputs: the frozen VAE's latents for a
  latent-diffusion encoder, normalised pixels for a ViT) and `forward_inputs` (inputs + captions
  -> named maps `{name: (N, C, h, w)}`, coarse to fine);
- what can be cached when it is frozen (`inputs_cacheable`: the input stage is expensive and
  frozen in every stage; the maps, when the whole encoder is frozen and deterministic);
- its export folder (`save_pretrained`, `from_export`), recorded in `encoder.json`;
- for encoders with a Teacher, the Stage I alignment (`make_distiller`).

    x = encoder.encode_inputs(images01)                    # (N, ...) e.g. VAE latents z0
    out = encoder.forward_inputs(x, captions, maps=("us3", "us6", "us8"))
    out.maps["us8"]                                        # (N, C, h, w)
    encoder(images01, captions)                            # both stages: {name: (N, C, h, w)}

Stochastic encoders (raw DIFT's noised input) take their noise as an argument
(`noise_shape(x)` says its shape), so the caller keys it per sample (training) or per episode
(evaluation) and the encoder itself stays a pure function.
"""

from __future__ import annotations

import difflib
import json
import os
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from robot_dift.config import Config, set_frozen
from robot_dift.errors import UserFacingError
from robot_dift.io_utils import atomic_dir, write_json_atomic

ENCODER_FILE = "encoder.json"  # what an export folder holds: {"name", "config", "format"}
EXPORT_FORMAT = 1
READOUTS = ("s2fpn", "concat", "single", "native")


class EncoderUnavailableError(UserFacingError, ImportError):
    """An encoder's third-party package is not installed; the message names what to install."""


# registry name -> config class, filled as the family modules define their config classes
_CONFIG_CLASSES: dict[str, type[EncoderConfig]] = {}


@dataclass(frozen=True)
class EncoderConfig(Config):
    """Base of every encoder's config. `name` is the registry entry; `source` where weights come
    from (a hub id, a local folder, an export folder; None = random weights at `arch`); `maps`
    what `forward` returns by default (None = the family's default)."""

    NAMES: ClassVar[tuple[str, ...]] = ()  # registry names this config class serves

    name: str
    source: str | None = None
    maps: tuple[str, ...] | None = None
    input_size: int | None = None  # square side of the preprocessed image; None = the family default

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for name in cls.__dict__.get("NAMES", ()):
            _CONFIG_CLASSES[name] = cls

    def __post_init__(self):
        allowed = type(self).NAMES
        if allowed and self.name not in allowed:
            raise ValueError(f"{type(self).__name__} serves encoders {allowed}; got name={self.name!r}")
        if self.maps is not None:
            set_frozen(self, "maps", tuple(self.maps))
            if not self.maps or len(set(self.maps)) != len(self.maps):
                raise ValueError(f"maps={self.maps} must be non-empty and distinct (or None)")
        if self.input_size is not None and self.input_size < 8:
            raise ValueError(f"input_size={self.input_size} must be >= 8 (or None)")

    @classmethod
    def from_dict(cls, data):
        if not cls.NAMES:  # the base class: the registry name picks the config class
            name = data.get("name")
            klass = _CONFIG_CLASSES.get(name)
            if klass is None:
                hint = difflib.get_close_matches(str(name), _CONFIG_CLASSES, n=1)
                raise ValueError(
                    f"unknown encoder {name!r}{f' (did you mean {hint[0]!r}?)' if hint else ''}; "
                    f"known: {', '.join(sorted(_CONFIG_CLASSES))}"
                )
            return klass.from_dict(data)
        return super().from_dict(data)


@dataclass
class EncoderOutput:
    """Maps of one pass, and what a Stage I Teacher needs of that pass."""

    maps: dict[str, torch.Tensor]  # {name: (N, C, h, w)}
    inputs: torch.Tensor | None = None  # the model inputs (e.g. z0), for the Teacher
    context: torch.Tensor | None = None  # the conditioning (e.g. caption embeddings), for the Teacher
    extras: dict[str, Any] = field(default_factory=dict)


class Encoder(nn.Module, ABC):
    """images (N, 3, S, S) float in [0, 1] (+ N captions) -> {map name: (N, C_k, h_k, w_k)}."""

    config: EncoderConfig
    input_size: int  # square side `encode_inputs` expects
    default_maps: tuple[str, ...]
    native_map: str  # the one map of its native single-map readout
    text_conditioned: ClassVar[bool] = False  # forward reads the captions
    inputs_cacheable: ClassVar[bool] = False  # encode_inputs is frozen and worth caching (a VAE)

    @property
    def stochastic(self) -> bool:
        """forward_inputs needs noise (`noise_shape`), e.g. raw DIFT's noised latent."""
        return False

    # -- what it produces ----------------------------------------------------------------------
    @abstractmethod
    def map_channels(self) -> dict[str, int]:
        """Channels of every map it can produce, coarse to fine."""

    @property
    def available_maps(self) -> tuple[str, ...]:
        return tuple(self.map_channels())

    @property
    def maps(self) -> tuple[str, ...]:
        return self.config.maps or self.default_maps

    def check_maps(self, maps: Sequence[str]) -> tuple[str, ...]:
        maps = tuple(maps)
        available = self.available_maps
        bad = [m for m in maps if m not in available]
        if bad or not maps:
            raise ValueError(
                f"{self.config.name}: map(s) {bad or '(none)'} are not produced by this encoder; "
                f"it has {', '.join(available)}"
            )
        return maps

    # -- the two stages --------------------------------------------------------------------------
    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) float [0, 1] at `input_size` -> model inputs (no grad when frozen)."""
        return images

    def noise_shape(self, inputs: torch.Tensor) -> tuple[int, ...] | None:
        """Shape of the noise `forward_inputs` needs for these inputs (None: deterministic)."""
        return None

    def ensemble_noise_shape(self, inputs: torch.Tensor, draws: int) -> tuple[int, ...]:
        """(N, n, c, h, w): `draws` noise draws per input, for encoders that average an ensemble."""
        return (inputs.shape[0], draws, *inputs.shape[1:])

    def flat_noise(self, inputs: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        """`noise` checked against `noise_shape(inputs)`, as (N n, c, h, w) in the inputs' dtype."""
        want = self.noise_shape(inputs)
        if noise is None or tuple(noise.shape) != want:
            raise ValueError(
                f"{self.config.name} needs noise of shape {want} (N, n, c, h, w); got "
                f"{None if noise is None else tuple(noise.shape)}"
            )
        return noise.to(inputs).flatten(0, 1)

    @abstractmethod
    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput: ...

    def forward(
        self,
        images: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        x = self.encode_inputs(images)
        if noise is None and self.stochastic:
            noise = torch.randn(self.noise_shape(x), device=x.device)
        return self.forward_inputs(x, texts, maps, noise).maps

    # -- frozen by construction -------------------------------------------------------------------
    def freeze(self) -> Encoder:
        """No gradients, eval mode that `train()` cannot undo."""
        self.requires_grad_(False)
        self._frozen = True
        self.eval()
        return self

    @property
    def frozen(self) -> bool:
        return getattr(self, "_frozen", False)

    def train(self, mode: bool = True):
        return super().train(False if self.frozen else mode)

    @property
    def maps_cacheable(self) -> bool:
        """Frozen and each frame's maps a function of that frame alone: computed once per frame and
        cached (a stochastic encoder's for a fixed set of noise draws; see train/stages.py)."""
        return self.frozen

    def fingerprint_module(self) -> nn.Module:
        """The module whose weights decide the maps (hashed to key feature caches)."""
        return self

    def input_fingerprint_module(self) -> nn.Module:
        """The module whose weights decide `encode_inputs` (hashed to key input caches)."""
        return self

    # -- export -----------------------------------------------------------------------------------
    @abstractmethod
    def save_weights(self, path: Path) -> None:
        """Write the weights into an (empty, temporary) export folder."""

    def save_pretrained(
        self,
        path: str | os.PathLike,
        extras: dict[str, Any] | None = None,
        tensors: dict[str, dict[str, torch.Tensor]] | None = None,
    ) -> Path:
        """Write the export folder atomically: the weights, `encoder.json` (name, config, `extras`) and
        any extra `tensors` as `<name>.safetensors` (e.g. the Stage I S2-FPN)."""
        from safetensors.torch import save_file  # lazy: heavy dependency (safetensors.torch pulls torch)

        path = Path(path)
        with atomic_dir(path) as tmp:
            self.save_weights(tmp)
            for name, group in (tensors or {}).items():
                save_file(
                    {k: v.detach().contiguous() for k, v in group.items()}, str(tmp / f"{name}.safetensors")
                )
            write_encoder_json(tmp, self.config.replace(source=None, input_size=self.input_size), extras)
        return path

    @classmethod
    @abstractmethod
    def build(cls, config: EncoderConfig, torch_dtype: torch.dtype | None = None) -> Encoder:
        """From `config.source` (hub id, folder or export folder), or random weights when it is None."""

    # -- the deployed path (robot_dift.policy.inference.prepare_for_inference, export-onnx) ---------
    def keep_fp32(self) -> None:
        """Put back into fp32 what must stay fp32 after the deployed path cast the encoder once
        (e.g. the Student's learned timestep: 261 is not representable in bf16); default: nothing."""

    def compile_for_inference(self, mode: str) -> None:
        """torch.compile the encoder in place for the deployed path (`nn.Module.compile`: the
        state-dict keys stay unchanged); default: the whole encoder as one module."""
        self.compile(mode=mode)

    def deployed_unet(self) -> tuple[nn.Module, torch.Tensor] | None:
        """(U-Net, its fixed timestep) of a single-pass U-Net encoder, the backbone graph that
        `robot-dift export-onnx` writes (with `deployed_latents`, its input stage); None: no ONNX export."""
        return None

    def deployed_latents(self) -> nn.Module | None:
        """The input stage that maps (N, 3, S, S) images on [0, 1] to the U-Net's clean latents z0 (a VAE
        or the tiny latent encoder): the `latents` graph of `robot-dift export-onnx`; None: none."""
        return None

    # -- Stage I ----------------------------------------------------------------------------------
    def make_distiller(self, config: Any) -> nn.Module | None:
        """The Stage I alignment to this encoder's Teacher (None: the encoder has no Teacher)."""
        return None


def write_encoder_json(path: Path, config: EncoderConfig, extras: dict[str, Any] | None = None) -> None:
    write_json_atomic(
        path / ENCODER_FILE,
        {"format": EXPORT_FORMAT, "name": config.name, "config": config.to_dict(), **(extras or {})},
    )


def read_encoder_json(path: str | os.PathLike) -> dict[str, Any] | None:
    """The export record of a folder, or None when the folder is not an encoder export."""
    file = Path(path) / ENCODER_FILE
    if not file.is_file():
        return None
    data = json.loads(file.read_text())
    if not isinstance(data, dict) or "name" not in data or "config" not in data:
        raise ValueError(f"{file}: not an encoder export record (needs 'name' and 'config')")
    return data


def check_images_unit(images: torch.Tensor) -> None:
    """Raise unless images is a finite float (N, 3, H, W) tensor in [0, 1] (1e-3 tolerance).

    Value checks are skipped for tensors without data (the meta device)."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (N, 3, H, W); got shape {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be float in [0, 1]; got {images.dtype} (divide uint8 frames by 255)")
    if images.device.type == "meta":
        return
    mn, mx = float(images.min()), float(images.max())
    if not (mn >= -1e-3 and mx <= 1 + 1e-3):  # also catches NaN
        raise ValueError(f"images must lie in [0, 1]; got min={mn:.4g}, max={mx:.4g}")
