"""The policy-facing readout of an encoder's maps, by kind (paper Table 2b and the native rows).

    fusion, readout = build_readout("s2fpn", fpn, readout_config, encoder, n_views, text_dim)
    visual = fusion(maps)                         # (N V, C, H, W)
    e = readout(visual (N, V, C, H, W), text)     # (N, E)

kinds:
    s2fpn    S2-FPN over `fpn.maps` (coarse to fine; Eq. 6 / S4.3-S4.5), then the language readout
    concat   the maps upsampled to the finest, concatenated, one lateral + rho_out (Table 2b), then it
    single   one map (`fpn.maps` holds exactly one): lateral + rho_out, then the language readout
    native   the encoder's own: its native map through `single` (DINO: the last layer; CLIP/SigLIP:
             `last`; SD U-Nets: us6, DIFT's choice), or Diffusion Policy's spatial softmax (ResNet)
"""

from __future__ import annotations

from torch import nn

from robot_dift.readout.language import LanguageReadout, ReadoutConfig
from robot_dift.readout.s2fpn import S2FPN, FPNConfig
from robot_dift.readout.spatial_softmax import MapSelect, SpatialSoftmaxReadout

READOUT_KINDS = ("s2fpn", "concat", "single", "native")


def effective_fpn(kind: str, fpn: FPNConfig, native_map: str) -> FPNConfig:
    """The FPN config a readout kind actually builds (mode, and for `native` its one map)."""
    if kind not in READOUT_KINDS:
        raise ValueError(f"readout kind {kind!r}; allowed: {', '.join(READOUT_KINDS)}")
    if kind == "native":
        return fpn.replace(mode="single", maps=(native_map,))
    if kind == "single" and len(fpn.maps) != 1:
        raise ValueError(f"readout 'single' reads exactly one map; got maps={fpn.maps}")
    return fpn.replace(mode=kind)


def build_readout(
    kind: str,
    fpn: FPNConfig,
    readout: ReadoutConfig,
    map_channels: dict[str, int],
    native_map: str,
    native_kind: str,
    n_views: int,
    text_dim: int,
) -> tuple[nn.Module, nn.Module]:
    """(fusion: {map: (N, C, H, W)} -> (N, C', H', W'), readout: ((N, V, C', H', W'), text) -> (N, E))."""
    if kind == "native" and native_kind == "spatial_softmax":
        fusion = MapSelect(native_map, map_channels[native_map])
        head = SpatialSoftmaxReadout(fusion.out_channels, n_views, text_dim, out_dim=readout.out_dim)
        return fusion, head
    fusion = S2FPN(effective_fpn(kind, fpn, native_map), map_channels)
    return fusion, LanguageReadout(readout, fusion.out_channels, text_dim)
