"""VLA presets: `paper` (OpenVLA's sizes) and `tiny` (CPU widths, the same classes).

    resolve_vla("paper", ["openvla"])                              # OpenVLA: DINOv2-reg L/14 + SigLIP SO400M, Llama-2 7B
    resolve_vla("paper", ["robot-dift@runs/stage1/backbone_ema"])  # DIFT-VLA: the Stage I export + its S2-FPN
    resolve_vla("tiny", ["dinov2@runs/dino:L10", "siglip:L1"])     # registry parts, each "name[@source][:map]"

A tower spec is "openvla" (OpenVLA's own fused tower) or one or more registry parts
"encoder[@source][:map]"; a part's map defaults to "s2fpn" when its source is a Stage I export
carrying an S2-FPN, else to the encoder's native map (its last layer for a ViT).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from robot_dift.vla.config import LLAMA2_7B, S2FPN_MAP, LLMConfig, TowerConfig, TowerPart, VLAConfig

OPENVLA_TOWER = "openvla"
PRESETS = ("tiny", "paper")
# CPU widths: 64 px frames, patch 8 -> 8 x 8 = 64 tokens; a 2-layer Llama at width 64
TINY_DINO = dict(hidden_size=32, num_hidden_layers=3, num_attention_heads=2, mlp_ratio=4, patch_size=8)
TINY_SIGLIP = dict(
    hidden_size=48, num_hidden_layers=3, num_attention_heads=2, intermediate_size=96, patch_size=8
)
TINY_LLAMA = dict(
    hidden_size=64,
    intermediate_size=128,
    num_hidden_layers=2,
    num_attention_heads=4,
    num_key_value_heads=4,
    max_position_embeddings=512,
    rms_norm_eps=1e-5,
    vocab_size=515,  # the tiny byte tokenizer's (3 specials + 256 bytes + 256 action tokens)
    tie_word_embeddings=False,
)
TINY_SIZE, PAPER_SIZE = 64, 224


def parse_part(text: str, preset: str) -> TowerPart:
    """ "encoder[@source][:map]" -> a TowerPart at the preset's scale."""
    from robot_dift.encoders.registry import export_extras  # lazy: the registry pulls diffusers
    from robot_dift.presets import resolve_encoder  # lazy: the presets pull the policy stack

    head, sep, map_name = text.rpartition(":") if ":" in text.split("@")[-1] else (text, "", "")
    name, _, source = head.partition("@")
    if not name:
        raise ValueError(f"tower part {text!r}: expected 'encoder[@source][:map]'")
    encoder = resolve_encoder(preset, name, source or None)
    if not sep:
        carries_fpn = bool(
            encoder.source and Path(encoder.source).is_dir() and export_extras(encoder.source).get("fpn")
        )
        if carries_fpn:
            map_name = S2FPN_MAP
        else:
            from robot_dift.encoders import build_encoder  # lazy: builds the encoder once to read its maps

            map_name = build_encoder(encoder).native_map
    return TowerPart(encoder=encoder, map=map_name)


def resolve_tower(preset: str, towers: Sequence[str], grid: int | None = None) -> TowerConfig:
    if not towers:
        raise ValueError(f"give a tower: {OPENVLA_TOWER!r} or registry parts 'encoder[@source][:map]'")
    if OPENVLA_TOWER in towers:
        if len(towers) != 1:
            raise ValueError(
                f"tower {OPENVLA_TOWER!r} is OpenVLA's whole fused tower; give it alone, got {list(towers)}"
            )
        if preset == "tiny":
            return TowerConfig(
                kind="dinosiglip", dino_arch=TINY_DINO, siglip_arch=TINY_SIGLIP, image_size=TINY_SIZE
            )
        return TowerConfig(kind="dinosiglip", image_size=PAPER_SIZE)
    return TowerConfig(kind="registry", parts=tuple(parse_part(t, preset) for t in towers), grid=grid)


def resolve_vla(
    preset: str,
    towers: Sequence[str],
    llm_source: str | None = None,
    grid: int | None = None,
    **fields: Any,
) -> VLAConfig:
    """A complete VLAConfig at the preset's scale; `fields` are VLAConfig fields on top."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    tower = resolve_tower(preset, towers, grid)
    if llm_source is not None:
        llm = LLMConfig(source=llm_source)
    elif preset == "tiny":
        llm = LLMConfig(arch=TINY_LLAMA, tokenizer="tiny-bytes")
    else:
        llm = LLMConfig(arch=LLAMA2_7B)  # random weights: a tokenizer must come with llm.tokenizer
    if "image_size" not in fields:
        if tower.kind == "dinosiglip":
            fields["image_size"] = tower.image_size
        else:
            sizes = [p.encoder.input_size for p in tower.parts if p.encoder.input_size]
            fields["image_size"] = max(sizes) if sizes else (TINY_SIZE if preset == "tiny" else PAPER_SIZE)
    if tower.kind == "registry":
        tower = tower.replace(parts=_at_frame_size(tower.parts, int(fields["image_size"])))
    return VLAConfig(tower=tower, llm=llm, **fields)


def _at_frame_size(parts: Sequence[TowerPart], size: int) -> tuple[TowerPart, ...]:
    """A part with no source (random weights, so no resolution of its own) sees the frames at their size,
    as OpenVLA's two ViTs see one 224 px image: at the tiny preset a random SigLIP beside a DINO stand-in
    trained at 96 px then gives its 12 x 12 grid, not its preset's 64 px 8 x 8. A part with weights keeps the
    size it was trained or exported at (its frames are resized to it)."""
    return tuple(
        p
        if p.encoder.source or p.encoder.input_size == size
        else p.replace(encoder=p.encoder.replace(input_size=size))
        for p in parts
    )
