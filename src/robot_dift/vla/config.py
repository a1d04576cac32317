"""Configs of the VLA: OpenVLA's architecture (Prismatic) with any vision tower.

    TowerConfig   the vision tower: OpenVLA's own fused DINOv2-reg + SigLIP ("dinosiglip"), or
                  registry encoders' maps flattened to patch tokens ("registry"; DIFT-VLA: the
                  Robot-DIFT Student + its Stage I S2-FPN)
    LLMConfig     the language model (Llama-2 7B at paper scale), its tokenizer, <PAD> and padding
    VLAConfig     the whole policy: tower, projector (`fused-gelu-mlp`), LLM, action bins, the
                  camera it reads, what trains (projector / LoRA / full)

Presets (`vla.presets`): `paper` (real sizes) and `tiny` (CPU widths, the same classes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from robot_dift.config import Config, set_frozen
from robot_dift.encoders import EncoderConfig

TowerKind = Literal["dinosiglip", "registry"]
TOWER_KINDS = ("dinosiglip", "registry")
Mode = Literal["projector", "lora", "full"]
MODES = ("projector", "lora", "full")
S2FPN_MAP = "s2fpn"  # a registry tower part reading its export's Stage I S2-FPN output

# OpenVLA's `dinosiglip-vit-so-224px` (timm vit_large_patch14_reg4_dinov2.lvd142m and
# vit_so400m_patch14_siglip_224, both at 224 px) as transformers configs
DINO_L14_REG = dict(
    hidden_size=1024,
    num_hidden_layers=24,
    num_attention_heads=16,
    mlp_ratio=4,
    patch_size=14,
    num_register_tokens=4,
    layerscale_value=1e-5,
    layer_norm_eps=1e-6,
    hidden_act="gelu",
)
SIGLIP_SO400M_14 = dict(
    hidden_size=1152,
    num_hidden_layers=27,
    num_attention_heads=16,
    intermediate_size=4304,
    patch_size=14,
    layer_norm_eps=1e-6,
    hidden_act="gelu_pytorch_tanh",
    vision_use_head=True,  # the checkpoint's attention-pool head (unused by the patch tokens)
)
# Llama-2 7B (meta-llama/Llama-2-7b-hf), vocabulary as OpenVLA's: 32000 + <PAD>, padded to 32064
LLAMA2_7B = dict(
    hidden_size=4096,
    intermediate_size=11008,
    num_hidden_layers=32,
    num_attention_heads=32,
    num_key_value_heads=32,
    max_position_embeddings=4096,
    rms_norm_eps=1e-5,
    rope_theta=10000.0,
    vocab_size=32000,
    tie_word_embeddings=False,
)


@dataclass(frozen=True)
class TowerPart(Config):
    """One registry encoder of a registry tower and the map it gives tokens from."""

    encoder: EncoderConfig
    map: str = S2FPN_MAP  # one of the encoder's maps, or "s2fpn": its export's S2-FPN output

    def __post_init__(self):
        if not self.map:
            raise ValueError("TowerPart.map is empty; give one of the encoder's maps or 's2fpn'")


@dataclass(frozen=True)
class TowerConfig(Config):
    kind: TowerKind = "dinosiglip"
    # dinosiglip: transformers config fields of the two ViTs (random weights) and optional weights
    # folders / hub ids (e.g. facebook/dinov2-with-registers-large, google/siglip-so400m-patch14-224)
    dino_arch: dict[str, Any] | None = None
    siglip_arch: dict[str, Any] | None = None
    dino_source: str | None = None
    siglip_source: str | None = None
    image_size: int = 224
    # registry: the parts' tokens are concatenated by channel (equal token counts required)
    parts: tuple[TowerPart, ...] = ()
    grid: int | None = None  # average-pool every part's map to grid x grid tokens (None: as produced)

    def __post_init__(self):
        set_frozen(self, "parts", tuple(self.parts))
        if self.kind not in TOWER_KINDS:
            raise ValueError(f"tower kind={self.kind!r}; allowed: {', '.join(TOWER_KINDS)}")
        if self.kind == "registry" and not self.parts:
            raise ValueError("a registry tower needs at least one part (encoder + map)")
        if self.kind == "dinosiglip" and self.parts:
            raise ValueError(f"the dinosiglip tower takes no registry parts; got {len(self.parts)}")
        if self.grid is not None and self.grid < 1:
            raise ValueError(f"tower grid={self.grid} must be >= 1 (or None)")
        if self.image_size < 8:
            raise ValueError(f"tower image_size={self.image_size} must be >= 8")


@dataclass(frozen=True)
class LLMConfig(Config):
    source: str | None = None  # a Llama folder / hub id (from_pretrained); None: random at `arch`
    arch: dict[str, Any] | None = None  # LlamaConfig fields for random weights
    tokenizer: str | None = None  # a tokenizer folder; None: the source's; "tiny-bytes": the tiny one
    pad_to_multiple_of: int = 64

    def __post_init__(self):
        if self.source is None and self.arch is None:
            raise ValueError("LLMConfig needs a source (Llama weights) or an arch (random weights)")
        if self.pad_to_multiple_of < 1:
            raise ValueError(f"pad_to_multiple_of={self.pad_to_multiple_of} must be >= 1")


@dataclass(frozen=True)
class VLAConfig(Config):
    tower: TowerConfig
    llm: LLMConfig
    action_dim: int = 7  # Da: action tokens decoded per forward pass
    n_bins: int = 256
    camera: str = "corner"  # the one image OpenVLA reads (third-person)
    image_size: int = 224  # side of the frames the policy is given
    mode: Mode = "lora"  # projector | lora (projector + LoRA on the LLM) | full (projector + LLM)
    train_tower: bool = False  # full fine-tuning of OpenVLA's own tower (registry towers stay frozen)
    lora_rank: int = 32  # OpenVLA's fine-tuning recipe: r=32, alpha=min(r, 16), dropout 0
    lora_dropout: float = 0.0
    gripper_dims: tuple[int, ...] = (-1,)  # action dimensions left unnormalised (OpenVLA's mask)
    max_text_tokens: int = 128  # prompt + actions + </s>, a guard against runaway instructions

    def __post_init__(self):
        set_frozen(self, "gripper_dims", tuple(int(g) for g in self.gripper_dims))
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r}; allowed: {', '.join(MODES)}")
        if self.action_dim < 1:
            raise ValueError(f"action_dim={self.action_dim} must be >= 1")
        if self.n_bins < 2:
            raise ValueError(f"n_bins={self.n_bins} must be >= 2")
        if self.train_tower and self.tower.kind != "dinosiglip":
            raise ValueError(
                "train_tower=True fine-tunes OpenVLA's own tower; registry towers (DIFT-VLA) stay frozen"
            )
        if self.train_tower and self.mode != "full":
            raise ValueError(f"train_tower=True needs mode='full'; got mode={self.mode!r}")
        if self.lora_rank < 1 or not 0 <= self.lora_dropout < 1:
            raise ValueError(
                f"need lora_rank >= 1, 0 <= lora_dropout < 1; got {self.lora_rank=}, {self.lora_dropout=}"
            )
        bad = [g for g in self.gripper_dims if not -self.action_dim <= g < self.action_dim]
        if bad:
            raise ValueError(f"gripper_dims {bad} out of range for action_dim={self.action_dim}")
        if self.image_size < 8:
            raise ValueError(f"image_size={self.image_size} must be >= 8")
