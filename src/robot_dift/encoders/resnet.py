"""`resnet18-gn`: Diffusion Policy's standard image encoder, trained from scratch with the policy.

ResNet-18's layout (2-2-2-2 BasicBlocks) with BatchNorm replaced by GroupNorm (channels // 16
groups), as Diffusion Policy (Chi et al.) and robomimic's ResNet18Conv use it. `width` 64 is
ResNet-18; a smaller width is "a narrower ResNet of the same design" (ResNet-18/2 at 32). Maps
`res4, res3, res2, res1` (coarse to fine, as S2-FPN reads them) are the outputs of the four stages
(strides 32, 16, 8, 4); its native readout is
Diffusion Policy's spatial softmax over `res4` (`robot_dift.readout.spatial_softmax`). It has no
pretrained weights and no Teacher: Stage II trains it with the policy (it is never frozen).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from robot_dift.encoders.base import (
    Encoder,
    EncoderConfig,
    EncoderOutput,
    check_images_unit,
    read_encoder_json,
)
from robot_dift.hub import resolve_source

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
WEIGHTS = "resnet.safetensors"


@dataclass(frozen=True)
class ResNetConfig(EncoderConfig):
    NAMES = ("resnet18-gn",)

    name: str = "resnet18-gn"
    width: int = 64  # 64 = ResNet-18

    def __post_init__(self):
        super().__post_init__()
        if self.width < 16 or self.width % 16:
            raise ValueError(
                f"width={self.width} must be a positive multiple of 16 (GroupNorm of channels // 16)"
            )


def _gn(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return F.relu(out + (self.down(x) if self.down is not None else x))


class ResNetEncoder(Encoder):
    default_maps = ("res4",)
    native_map = "res4"

    def __init__(self, config: ResNetConfig):
        super().__init__()
        self.config = config
        width = config.width
        self.input_size = int(config.input_size or 64)
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, 2, 3, bias=False), _gn(width), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        widths = [width, 2 * width, 4 * width, 8 * width]
        layers, c_in = [], width
        for i, c in enumerate(widths):
            layers.append(nn.Sequential(BasicBlock(c_in, c, 1 if i == 0 else 2), BasicBlock(c, c, 1)))
            c_in = c
        self.layers = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def build(cls, config: ResNetConfig, torch_dtype: torch.dtype | None = None) -> ResNetEncoder:
        encoder = cls(config)
        if config.source is not None:
            path = resolve_source(config.source, "resnet18-gn weights")
            if read_encoder_json(path) is None or not (path / WEIGHTS).is_file():
                raise FileNotFoundError(
                    f"{str(path)!r} is not a resnet18-gn export (needs encoder.json and {WEIGHTS})"
                )
            encoder.load_state_dict(load_file(str(path / WEIGHTS)))
        return encoder.to(torch_dtype) if torch_dtype is not None else encoder

    def map_channels(self) -> dict[str, int]:
        w = self.config.width
        return {"res4": 8 * w, "res3": 4 * w, "res2": 2 * w, "res1": w}  # coarse (stride 32) to fine (4)

    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """[0, 1] (N, 3, H, W) -> ImageNet-normalised, in the weights' dtype (normalised in fp32)."""
        check_images_unit(images)
        x = (images.float() - self.mean.float()) / self.std.float()
        return x.to(self.stem[0].weight.dtype)  # (N, 3, H, W)

    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput:
        maps = self.check_maps(maps or self.maps)
        deepest = max(int(m[3:]) for m in maps)
        x, out = self.stem(inputs), {}
        for i, layer in enumerate(self.layers[:deepest], start=1):
            x = layer(x)
            if f"res{i}" in maps:
                out[f"res{i}"] = x
        return EncoderOutput({m: out[m] for m in maps}, inputs=inputs)

    def save_weights(self, path: Path) -> None:
        save_file({k: v.detach().contiguous() for k, v in self.state_dict().items()}, str(path / WEIGHTS))
