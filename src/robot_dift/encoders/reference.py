"""Reference arms for a comparison grid: a floor (`blind`), a ceiling for perception (`oracle-state`)
and the architecture without training (`frozen-random`), behind the same policy, head, data and
budgets as every encoder.

    blind          no image information: one constant map (a single zero token), so the readout gets
                   no visual tokens that depend on the frames and the policy acts on proprioception and
                   language alone. Its actions are bitwise the same whatever the images are.
    oracle-state   the simulator's object state in place of image features: `blind`'s constant token,
                   and the policy's state is the proprioception followed by the poses of the task's
                   objects as the env knows them (MetaWorld obs[4:18], `object_state`). Its registry
                   entry declares it (`state_obs=("object_state",)`, `uses_frames=False`): the grid
                   records the object state in its demos, training reads it as state, evaluation gives
                   the env's and renders no frame. Perfect perception, with the same policy behind it.
    frozen-random  Robot-DIFT's architecture with random weights, frozen: the Student U-Net
                   re-initialised (diffusers' own init, seeded by `init_seed`) on top of the same
                   frozen input stage every Robot-DIFT arm has (the VAE and the caption encoder of
                   its source); S2-FPN and the readout train in Stage II as for every frozen arm.

    config = BlindConfig()                                        # name="blind"
    encoder = build_encoder(config)                               # no weights at all
    encoder = build_encoder(FrozenRandomConfig(source="runs/grid/standins/teacher-..."))
    encoder = build_encoder(OracleStateConfig())                  # blind's token; the state carries it

A gap between an arm and `blind` is what the images give that arm; the gap between `oracle-state` and
`blind` is what perfect perception of the objects would give, the room an encoder has to fill; a gap between a trained encoder
and `frozen-random` is what training the representation gives over the architecture alone. A grid
whose encoders all sit at `blind` cannot tell encoders apart, whatever it says about them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from robot_dift.encoders.base import Encoder, EncoderConfig, EncoderOutput, read_encoder_json
from robot_dift.encoders.latent_diffusion import default_input_size
from robot_dift.encoders.robot_dift import RobotDiftConfig, RobotDiftEncoder
from robot_dift.hub import resolve_source

BLIND_MAP = "blank"


@dataclass(frozen=True)
class BlindConfig(EncoderConfig):
    NAMES = ("blind",)

    name: str = "blind"
    input_size: int | None = 8  # the smallest frames the policy's preprocessing may make; never read
    channels: int = 8  # width of its one constant token (what the readout projects from)

    def __post_init__(self):
        super().__post_init__()
        if self.channels < 1:
            raise ValueError(f"channels={self.channels} must be >= 1")
        if self.maps is not None and self.maps != (BLIND_MAP,):
            raise ValueError(f"maps={self.maps}: the blind encoder has one map, {BLIND_MAP!r}")


class BlindEncoder(Encoder):
    """Images -> one all-zero (N, C, 1, 1) map: no parameter, no dependence on the frames."""

    default_maps = (BLIND_MAP,)
    native_map = BLIND_MAP

    def __init__(self, config: BlindConfig):
        super().__init__()
        self.config = config
        self.input_size = config.input_size or 8

    @classmethod
    def build(cls, config: BlindConfig, torch_dtype: torch.dtype | None = None) -> BlindEncoder:
        return cls(config)  # nothing to load: an export folder holds only its record

    def map_channels(self) -> dict[str, int]:
        return {BLIND_MAP: self.config.channels}

    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        return images.new_zeros(images.shape[0], 1)  # (N, 1): nothing of the frame is kept

    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput:
        self.check_maps(maps or self.maps)
        blank = torch.zeros(inputs.shape[0], self.config.channels, 1, 1, device=inputs.device)  # (N, C, 1, 1)
        return EncoderOutput({BLIND_MAP: blank})

    def save_weights(self, path: Path) -> None:
        """No weights: the export's encoder.json is the whole encoder."""


@dataclass(frozen=True)
class OracleStateConfig(BlindConfig):
    NAMES = ("oracle-state",)

    name: str = "oracle-state"


class OracleStateEncoder(BlindEncoder):
    """`blind`'s constant map: the object state reaches the policy as state, not through this encoder
    (the registry entry's `state_obs`), so a policy with it sees the objects and never a frame."""


@dataclass(frozen=True)
class FrozenRandomConfig(RobotDiftConfig):
    NAMES = ("frozen-random",)

    name: str = "frozen-random"
    learn_timestep: bool = False  # frozen: the timestep stays at timestep_init
    init_seed: int = 0  # the random U-Net's initialisation (the same for every training seed)


class FrozenRandomEncoder(RobotDiftEncoder):
    """The Robot-DIFT Student's U-Net at random initialisation; from an export, the random weights
    that export saved (so a policy's encoder/ folder reloads the same network)."""

    @classmethod
    def build(cls, config: FrozenRandomConfig, torch_dtype: torch.dtype | None = None) -> FrozenRandomEncoder:
        if config.source is None:
            raise ValueError(
                "frozen-random needs a source for its architecture and its frozen input stage: SD2.1, the "
                "tiny teacher folder (the grid gives it the teacher stand-in), or a frozen-random export"
            )
        path = resolve_source(config.source, "frozen-random architecture")
        record = read_encoder_json(path)
        if record is not None and record["name"] != "frozen-random":
            raise ValueError(f"{path} is an export of {record['name']!r}, not of frozen-random")
        if record is not None:  # an export of this encoder: its (random) weights as saved
            return super().build(config, torch_dtype)  # type: ignore[return-value]
        components = cls.load_components(str(path), torch_dtype)
        from diffusers import UNet2DConditionModel  # lazy: heavy dependency (diffusers)

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.init_seed)
            unet = UNet2DConditionModel.from_config(components.unet.config)
        if unet.dtype != components.unet.dtype:
            unet = unet.to(dtype=components.unet.dtype)
        components = replace(components, unet=unet)
        return cls(components, config, default_input_size(config, components))

    def make_distiller(self, config):
        return None  # no Teacher: the point of this arm is that nothing trains the representation
