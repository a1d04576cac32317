"""Named decoder maps of a diffusers `UNet2DConditionModel`: `mid, us1 ... us10`.

Numbering (CleanDIFT, kept by the paper; docs/facts.md section 1): inside decoder `up_blocks[i]`
(i = 0..3), layer j (the resnet, then its attention when the block has one) is `us(3i + j + 1)`,
except that in blocks with an upsampler slot `3i + 3` is the upsampler's output. For SD2.1:

    mid   mid_block                      1280 x  4 x  4   (256 px image, 32 x 32 latent)
    us1/2 up_blocks[0].resnets[0/1]      1280 x  4 x  4
    us3   up_blocks[0].upsamplers[0]     1280 x  8 x  8
    us4/5 up_blocks[1].attentions[0/1]   1280 x  8 x  8
    us6   up_blocks[1].upsamplers[0]     1280 x 16 x 16
    us7/8 up_blocks[2].attentions[0/1]    640 x 16 x 16
    us9   up_blocks[2].upsamplers[0]      640 x 32 x 32
    us10  up_blocks[3].attentions[0]      320 x 32 x 32

The maps are read with forward hooks on the plain diffusers model (so attention processors,
gradient checkpointing and every diffusers version behave as upstream), and the forward stops
right after the deepest requested map: nothing below it in the decoder is computed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from diffusers import UNet2DConditionModel
from torch import nn

from robot_dift.constants import UNET_MAP_NAMES


class _StopForward(Exception):
    """Raised by the hook of the deepest requested map to end the U-Net forward early."""


def unet_tap_modules(unet: UNet2DConditionModel) -> dict[str, nn.Module]:
    """Map name -> the module whose output is that map, for any UNet2DConditionModel config."""
    # a U-Net without a mid block (a pruned Student, robot_dift.backbone.prune) has no "mid" map
    taps: dict[str, nn.Module] = {"mid": unet.mid_block} if unet.mid_block is not None else {}
    for i, block in enumerate(unet.up_blocks):
        layers = list(block.attentions) if getattr(block, "attentions", None) else list(block.resnets)
        for j in range(3):
            index = 3 * i + j + 1
            if j == 2 and getattr(block, "upsamplers", None):
                module = block.upsamplers[0]
            elif j < len(layers):
                module = layers[j]
            else:
                continue
            taps[f"us{index}"] = module
    return {name: taps[name] for name in UNET_MAP_NAMES if name in taps}


def validate_map_names(names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(names)
    if not names:
        raise ValueError(f"at least one map is required; choose from {', '.join(UNET_MAP_NAMES)}")
    bad = [n for n in names if n not in UNET_MAP_NAMES]
    if bad:
        raise ValueError(f"unknown U-Net map(s) {bad}; valid maps are {', '.join(UNET_MAP_NAMES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate map names in {list(names)}")
    return names


def _as_tensor(output) -> torch.Tensor:
    # Transformer2DModel is called with return_dict=False inside the up blocks and returns a tuple.
    return output[0] if isinstance(output, tuple) else output


class UNetFeatureExtractor(nn.Module):
    """Wraps a `UNet2DConditionModel` to return named decoder maps instead of the noise prediction.

    `forward(sample, timestep, encoder_hidden_states, maps)` -> {name: (B, C_k, H_k, W_k)}, in the
    order requested. With `early_stop=True` (default) the forward ends after the deepest map.
    """

    def __init__(self, unet: UNet2DConditionModel, early_stop: bool = True):
        super().__init__()
        self.unet = unet
        self.early_stop = early_stop
        self._taps = unet_tap_modules(unet)

    @property
    def available_maps(self) -> tuple[str, ...]:
        return tuple(self._taps)

    def map_channels(self) -> dict[str, int]:
        """Channels of each map, from the config (no forward needed)."""
        out_channels = list(reversed(self.unet.config.block_out_channels))
        channels = {"mid": self.unet.config.block_out_channels[-1]} if "mid" in self._taps else {}
        for name in self._taps:
            if name == "mid":
                continue
            block = (int(name[2:]) - 1) // 3
            channels[name] = out_channels[block]
        return channels

    def forward(
        self,
        sample: torch.Tensor,  # (B, c, h, w) latent
        timestep: torch.Tensor | float | int,  # scalar or (B,)
        encoder_hidden_states: torch.Tensor,  # (B, L, D)
        maps: Sequence[str],
    ) -> dict[str, torch.Tensor]:
        maps = validate_map_names(maps)
        missing = [m for m in maps if m not in self._taps]
        if missing:
            raise ValueError(f"map(s) {missing} do not exist in this U-Net; it has {', '.join(self._taps)}")
        order = list(self._taps)
        deepest = max(maps, key=order.index)
        captured: dict[str, torch.Tensor] = {}
        handles = []

        def make_hook(name: str):
            def hook(_module, _inputs, output):
                captured[name] = _as_tensor(output)
                if self.early_stop and name == deepest:
                    raise _StopForward

            return hook

        try:
            for name in maps:
                handles.append(self._taps[name].register_forward_hook(make_hook(name)))
            try:
                self.unet(sample, timestep, encoder_hidden_states=encoder_hidden_states, return_dict=False)
            except _StopForward:
                pass
        finally:
            for handle in handles:
                handle.remove()
        return {name: captured[name] for name in maps}
