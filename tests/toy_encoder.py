"""A toy encoder from outside the package: one file and one registry line, as a plugin would add one.

`tests/test_encoder_plugin.py` registers it (`register_encoder(SPEC)`) and runs Stage II, closed-loop
evaluation, a grid plan and a report with it; nothing in `robot_dift` knows its name.

    images (N, 3, S, S) in [0, 1] -> "p4": 1x1 conv of the 4x4-average-pooled image (N, 8, S/4, S/4)
                                  -> "p8": 1x1 conv of "p4" pooled 2x2             (N, 16, S/8, S/8)

Random weights drawn from `init_seed` (source None), or an export folder's `toy.safetensors`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from robot_dift.encoders import EncoderSpec
from robot_dift.encoders.base import Encoder, EncoderConfig, EncoderOutput

NAME = "toy-plugin"  # no registry entry or package module has this name
WEIGHTS = "toy.safetensors"
CHANNELS = {"p8": 16, "p4": 8}  # coarse to fine


@dataclass(frozen=True)
class ToyConfig(EncoderConfig):
    NAMES = (NAME,)

    name: str = NAME
    init_seed: int = 0


class ToyEncoder(Encoder):
    default_maps = ("p8", "p4")
    native_map = "p8"

    def __init__(self, config: ToyConfig):
        super().__init__()
        self.config = config
        self.input_size = config.input_size or 32
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.init_seed)
            self.fine = nn.Conv2d(3, CHANNELS["p4"], 1)
            self.coarse = nn.Conv2d(CHANNELS["p4"], CHANNELS["p8"], 1)

    @classmethod
    def build(cls, config: ToyConfig, torch_dtype: torch.dtype | None = None) -> ToyEncoder:
        encoder = cls(config)
        if config.source is not None:
            from safetensors.torch import load_file

            encoder.load_state_dict(load_file(str(Path(config.source) / WEIGHTS)))
        return encoder.to(torch_dtype) if torch_dtype is not None else encoder

    def map_channels(self) -> dict[str, int]:
        return dict(CHANNELS)

    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput:
        wanted = self.check_maps(maps or self.maps)
        p4 = self.fine(F.avg_pool2d(inputs.to(self.fine.weight.dtype), 4))
        p8 = self.coarse(F.avg_pool2d(torch.relu(p4), 2))
        out = {"p4": p4, "p8": p8}
        return EncoderOutput({m: out[m] for m in wanted})

    def save_weights(self, path: Path) -> None:
        from safetensors.torch import save_file

        save_file({k: v.detach().contiguous() for k, v in self.state_dict().items()}, str(path / WEIGHTS))


SPEC = EncoderSpec(
    NAME,
    "Toy (plugin)",
    "Reference",
    ToyEncoder,
    ToyConfig,
    paper={"input_size": 224},
    tiny={"input_size": 32},
    default_maps=ToyEncoder.default_maps,
    input_follows_frames=True,
    reference="tests/toy_encoder.py: an encoder registered from outside the package",
    channels=lambda: dict(CHANNELS),
)
