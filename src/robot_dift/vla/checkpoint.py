"""OpenVLA's published checkpoint (`openvla/openvla-7b`, Hugging Face layout) <-> this VLA's names.

OpenVLA's HF port (prismatic/extern/hf/modeling_prismatic.py) holds timm ViTs; this VLA holds
transformers' Dinov2WithRegisters / SiglipVision models. The name list of the checkpoint is
generated here from the architecture (`openvla_names`), so it can be checked without the weights:

    vision_backbone.featurizer.*        timm vit_large_patch14_reg4_dinov2 at img_size 224
        cls_token (1, 1, D)  reg_token (1, 4, D)  pos_embed (1, 256, D)   (no_embed_class: patches only)
        patch_embed.proj.{weight (D, 3, 14, 14), bias}
        blocks.<i>.{norm1, norm2}.{weight, bias}  attn.qkv.{weight (3D, D), bias}  attn.proj.{weight, bias}
        blocks.<i>.ls1.scale_factor, ls2.scale_factor (D)    (LayerScale gamma, renamed by the HF port)
        blocks.<i>.mlp.fc1.{weight (4D, D), bias}  mlp.fc2.{weight (D, 4D), bias}   norm.{weight, bias}
    vision_backbone.fused_featurizer.*  timm vit_so400m_patch14_siglip_224 (no class token, MAP head)
        pos_embed (1, 256, D)  patch_embed.proj.*  blocks.<i>.* as above without LayerScale  norm.*
        attn_pool.latent (1, 1, D)  attn_pool.q.{weight (D, D), bias}  attn_pool.kv.{weight (2D, D), bias}
        attn_pool.proj.*  attn_pool.norm.*  attn_pool.mlp.fc1.*  attn_pool.mlp.fc2.*
    projector.fc1 / fc2 / fc3.{weight, bias}                           same names here
    language_model.model.embed_tokens.weight (32064, 4096)  ...  language_model.lm_head.weight  (Llama, same names)

Conversions: timm's fused qkv is split into q/k/v (rows [0:D], [D:2D], [2D:3D]); SigLIP's MAP head q
and kv are stacked into nn.MultiheadAttention's in_proj; DINOv2's timm pos_embed has no CLS row
(no_embed_class), so transformers' CLS position embedding is zero (CLS gets none, as in timm); the
transformers-only `mask_token` (used only for masked-image training) is zero.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch

from robot_dift.errors import UserFacingError
from robot_dift.vla.config import LLMConfig, VLAConfig

DINO = "vision_backbone.featurizer."
SIGLIP = "vision_backbone.fused_featurizer."
OURS_DINO, OURS_SIGLIP = "tower.dino.", "tower.siglip."
OURS_ONLY = ("tower.dino.embeddings.mask_token",)  # transformers-only, zero (not in the checkpoint)


class CheckpointMismatchError(UserFacingError, ValueError):
    """A checkpoint's tensors do not match the model's names or shapes (listed in the message)."""


# -- the checkpoint's names, generated from the architecture -------------------------------------
def timm_vit_names(
    depth: int,
    dim: int,
    mlp: int,
    patch: int,
    tokens: int,
    registers: int,
    class_token: bool,
    layer_scale: bool,
    map_head: bool,
) -> dict[str, tuple[int, ...]]:
    """Parameter names and shapes of a timm VisionTransformer (0.9.x) as OpenVLA's HF port holds it."""
    names: dict[str, tuple[int, ...]] = {}
    if class_token:
        names["cls_token"] = (1, 1, dim)
    if registers:
        names["reg_token"] = (1, registers, dim)
    names["pos_embed"] = (1, tokens, dim)
    names["patch_embed.proj.weight"] = (dim, 3, patch, patch)
    names["patch_embed.proj.bias"] = (dim,)
    for i in range(depth):
        b = f"blocks.{i}."
        names.update({f"{b}norm1.weight": (dim,), f"{b}norm1.bias": (dim,)})
        names.update({f"{b}attn.qkv.weight": (3 * dim, dim), f"{b}attn.qkv.bias": (3 * dim,)})
        names.update({f"{b}attn.proj.weight": (dim, dim), f"{b}attn.proj.bias": (dim,)})
        if layer_scale:
            names[f"{b}ls1.scale_factor"] = (dim,)
        names.update({f"{b}norm2.weight": (dim,), f"{b}norm2.bias": (dim,)})
        names.update({f"{b}mlp.fc1.weight": (mlp, dim), f"{b}mlp.fc1.bias": (mlp,)})
        names.update({f"{b}mlp.fc2.weight": (dim, mlp), f"{b}mlp.fc2.bias": (dim,)})
        if layer_scale:
            names[f"{b}ls2.scale_factor"] = (dim,)
    names.update({"norm.weight": (dim,), "norm.bias": (dim,)})
    if map_head:
        a = "attn_pool."
        names[f"{a}latent"] = (1, 1, dim)
        names.update({f"{a}q.weight": (dim, dim), f"{a}q.bias": (dim,)})
        names.update({f"{a}kv.weight": (2 * dim, dim), f"{a}kv.bias": (2 * dim,)})
        names.update({f"{a}proj.weight": (dim, dim), f"{a}proj.bias": (dim,)})
        names.update({f"{a}norm.weight": (dim,), f"{a}norm.bias": (dim,)})
        names.update({f"{a}mlp.fc1.weight": (mlp, dim), f"{a}mlp.fc1.bias": (mlp,)})
        names.update({f"{a}mlp.fc2.weight": (dim, mlp), f"{a}mlp.fc2.bias": (dim,)})
    return names


def llama_names(
    layers: int, dim: int, inter: int, vocab: int, kv_dim: int | None = None
) -> dict[str, tuple[int, ...]]:
    kv_dim = kv_dim or dim
    names = {"model.embed_tokens.weight": (vocab, dim)}
    for i in range(layers):
        b = f"model.layers.{i}."
        names.update(
            {
                f"{b}self_attn.q_proj.weight": (dim, dim),
                f"{b}self_attn.k_proj.weight": (kv_dim, dim),
                f"{b}self_attn.v_proj.weight": (kv_dim, dim),
                f"{b}self_attn.o_proj.weight": (dim, dim),
                f"{b}mlp.gate_proj.weight": (inter, dim),
                f"{b}mlp.up_proj.weight": (inter, dim),
                f"{b}mlp.down_proj.weight": (dim, inter),
                f"{b}input_layernorm.weight": (dim,),
                f"{b}post_attention_layernorm.weight": (dim,),
            }
        )
    names.update({"model.norm.weight": (dim,), "lm_head.weight": (vocab, dim)})
    return names


def openvla_names(policy) -> dict[str, tuple[int, ...]]:
    """Every tensor name of OpenVLA's HF checkpoint, with its shape, for a VLA of this architecture
    (paper scale: openvla/openvla-7b; the same rules at any width). Needs the dinosiglip tower."""
    tower = policy.tower
    if getattr(tower, "kind", None) != "dinosiglip":
        raise ValueError("OpenVLA's checkpoint names describe its own dinosiglip tower; this VLA has another")
    d, s = tower.dino.config, tower.siglip.config
    grid = tower.config.image_size // int(d.patch_size)
    names = {
        DINO + k: v
        for k, v in timm_vit_names(
            d.num_hidden_layers,
            d.hidden_size,
            int(d.hidden_size * d.mlp_ratio),
            d.patch_size,
            grid * grid,
            d.num_register_tokens,
            True,
            True,
            False,
        ).items()
    }
    names.update(
        {
            SIGLIP + k: v
            for k, v in timm_vit_names(
                s.num_hidden_layers,
                s.hidden_size,
                s.intermediate_size,
                s.patch_size,
                grid * grid,
                0,
                False,
                False,
                bool(getattr(s, "vision_use_head", True)),
            ).items()
        }
    )
    for i, lin in enumerate((policy.projector.fc1, policy.projector.fc2, policy.projector.fc3), start=1):
        names[f"projector.fc{i}.weight"] = tuple(lin.weight.shape)
        names[f"projector.fc{i}.bias"] = tuple(lin.bias.shape)
    c = policy.language_model.config
    vocab = policy.language_model.get_input_embeddings().weight.shape[0]
    head_dim = c.hidden_size // c.num_attention_heads
    llm = llama_names(
        c.num_hidden_layers, c.hidden_size, c.intermediate_size, vocab, c.num_key_value_heads * head_dim
    )
    names.update({"language_model." + k: v for k, v in llm.items()})
    return names


# -- conversion ---------------------------------------------------------------------------------
def _vit_block(state: Mapping[str, torch.Tensor], src: str, i: int, dim: int) -> dict[str, torch.Tensor]:
    qkv_w, qkv_b = state[f"{src}blocks.{i}.attn.qkv.weight"], state[f"{src}blocks.{i}.attn.qkv.bias"]
    q_w, k_w, v_w = qkv_w.split(dim, dim=0)
    q_b, k_b, v_b = qkv_b.split(dim, dim=0)
    return {"q.weight": q_w, "k.weight": k_w, "v.weight": v_w, "q.bias": q_b, "k.bias": k_b, "v.bias": v_b}


def from_openvla(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """OpenVLA HF names -> this VLA's names (tensors converted where the layouts differ).

    Only the groups present are converted: a state with `language_model.*` alone (DIFT-VLA starting
    from OpenVLA's LLM) gives `language_model.*` alone."""
    out: dict[str, torch.Tensor] = {}
    used: set[str] = set()

    def take(name: str) -> torch.Tensor:
        used.add(name)
        return state[name]

    if DINO + "cls_token" in state:
        dim = state[DINO + "cls_token"].shape[-1]
        e = OURS_DINO + "embeddings."
        out[e + "cls_token"] = take(DINO + "cls_token")
        out[e + "register_tokens"] = take(DINO + "reg_token")
        pos = take(DINO + "pos_embed")  # (1, N, D): patches only (no_embed_class)
        out[e + "position_embeddings"] = torch.cat([pos.new_zeros(1, 1, dim), pos], dim=1)  # CLS: no position
        out[e + "patch_embeddings.projection.weight"] = take(DINO + "patch_embed.proj.weight")
        out[e + "patch_embeddings.projection.bias"] = take(DINO + "patch_embed.proj.bias")
        depth = 1 + max(int(k[len(DINO) :].split(".")[1]) for k in state if k.startswith(DINO + "blocks."))
        for i in range(depth):
            src, dst = f"{DINO}blocks.{i}.", f"{OURS_DINO}encoder.layer.{i}."
            qkv = _vit_block(state, DINO, i, dim)
            used.update({src + "attn.qkv.weight", src + "attn.qkv.bias"})
            for p in ("q", "k", "v"):
                out[f"{dst}attention.{p}_proj.weight"] = qkv[f"{p}.weight"]
                out[f"{dst}attention.{p}_proj.bias"] = qkv[f"{p}.bias"]
            for suffix in ("weight", "bias"):
                out[f"{dst}attention.o_proj.{suffix}"] = take(f"{src}attn.proj.{suffix}")
                out[f"{dst}norm1.{suffix}"] = take(f"{src}norm1.{suffix}")
                out[f"{dst}norm2.{suffix}"] = take(f"{src}norm2.{suffix}")
                out[f"{dst}mlp.fc1.{suffix}"] = take(f"{src}mlp.fc1.{suffix}")
                out[f"{dst}mlp.fc2.{suffix}"] = take(f"{src}mlp.fc2.{suffix}")
            out[f"{dst}layer_scale1.lambda1"] = take(f"{src}ls1.scale_factor")
            out[f"{dst}layer_scale2.lambda1"] = take(f"{src}ls2.scale_factor")
        out[OURS_DINO + "layernorm.weight"] = take(DINO + "norm.weight")
        out[OURS_DINO + "layernorm.bias"] = take(DINO + "norm.bias")
        out[e + "mask_token"] = pos.new_zeros(1, dim)
    if SIGLIP + "pos_embed" in state:
        pos = take(SIGLIP + "pos_embed")  # (1, N, D)
        dim = pos.shape[-1]
        e = OURS_SIGLIP + "embeddings."
        out[e + "position_embedding.weight"] = pos[0]
        out[e + "patch_embedding.weight"] = take(SIGLIP + "patch_embed.proj.weight")
        out[e + "patch_embedding.bias"] = take(SIGLIP + "patch_embed.proj.bias")
        depth = 1 + max(
            int(k[len(SIGLIP) :].split(".")[1]) for k in state if k.startswith(SIGLIP + "blocks.")
        )
        for i in range(depth):
            src, dst = f"{SIGLIP}blocks.{i}.", f"{OURS_SIGLIP}encoder.layers.{i}."
            qkv = _vit_block(state, SIGLIP, i, dim)
            used.update({src + "attn.qkv.weight", src + "attn.qkv.bias"})
            for p in ("q", "k", "v"):
                out[f"{dst}self_attn.{p}_proj.weight"] = qkv[f"{p}.weight"]
                out[f"{dst}self_attn.{p}_proj.bias"] = qkv[f"{p}.bias"]
            for suffix in ("weight", "bias"):
                out[f"{dst}self_attn.out_proj.{suffix}"] = take(f"{src}attn.proj.{suffix}")
                out[f"{dst}layer_norm1.{suffix}"] = take(f"{src}norm1.{suffix}")
                out[f"{dst}layer_norm2.{suffix}"] = take(f"{src}norm2.{suffix}")
                out[f"{dst}mlp.fc1.{suffix}"] = take(f"{src}mlp.fc1.{suffix}")
                out[f"{dst}mlp.fc2.{suffix}"] = take(f"{src}mlp.fc2.{suffix}")
        for suffix in ("weight", "bias"):
            out[f"{OURS_SIGLIP}post_layernorm.{suffix}"] = take(f"{SIGLIP}norm.{suffix}")
        a, h = SIGLIP + "attn_pool.", OURS_SIGLIP + "head."
        if a + "latent" in state:
            out[h + "probe"] = take(a + "latent")
            out[h + "attention.in_proj_weight"] = torch.cat([take(a + "q.weight"), take(a + "kv.weight")])
            out[h + "attention.in_proj_bias"] = torch.cat([take(a + "q.bias"), take(a + "kv.bias")])
            for suffix in ("weight", "bias"):
                out[f"{h}attention.out_proj.{suffix}"] = take(f"{a}proj.{suffix}")
                out[f"{h}layernorm.{suffix}"] = take(f"{a}norm.{suffix}")
                out[f"{h}mlp.fc1.{suffix}"] = take(f"{a}mlp.fc1.{suffix}")
                out[f"{h}mlp.fc2.{suffix}"] = take(f"{a}mlp.fc2.{suffix}")
    for k in state:
        if k.startswith(("projector.", "language_model.")):
            out[k] = take(k)
    left = sorted(k for k in state if k not in used)
    if left:
        raise CheckpointMismatchError(
            f"OpenVLA checkpoint: {len(left)} unexpected tensor(s) no part of this VLA takes: {', '.join(left[:8])}"
            + (" ..." if len(left) > 8 else "")
        )
    return out


def check_state(
    model_state: Mapping[str, torch.Tensor], state: Mapping[str, torch.Tensor], where: str
) -> None:
    """Raise one line listing missing / unexpected names and shape mismatches."""
    missing = sorted(set(model_state) - set(state))
    unexpected = sorted(set(state) - set(model_state))
    shapes = [
        f"{k} {tuple(state[k].shape)} != {tuple(model_state[k].shape)}"
        for k in sorted(set(state) & set(model_state))
        if tuple(state[k].shape) != tuple(model_state[k].shape)
    ]
    if missing or unexpected or shapes:

        def show(items):
            return ", ".join(items[:6]) + (f" ... ({len(items)} in all)" if len(items) > 6 else "")

        parts = []
        if missing:
            parts.append(f"missing {show(missing)}")
        if unexpected:
            parts.append(f"unexpected {show(unexpected)}")
        if shapes:
            parts.append(f"wrong shapes {show(shapes)}")
        raise CheckpointMismatchError(f"{where}: " + "; ".join(parts))


def load_converted(
    policy, state: Mapping[str, torch.Tensor], where: str, prefixes: tuple[str, ...] | None = None
) -> None:
    """Load OpenVLA-named `state` into `policy` (strict over `prefixes`: all of it by default)."""
    converted = from_openvla(state)
    model_state = {k: v for k, v in policy.state_dict().items() if prefixes is None or k.startswith(prefixes)}
    check_state(model_state, converted, where)
    policy.load_state_dict(converted, strict=prefixes is None, assign=True)


# -- loading the published checkpoint --------------------------------------------------------------
def _read_safetensors(path: Path, keep: tuple[str, ...] | None = None) -> dict[str, torch.Tensor]:
    from safetensors import safe_open  # lazy: heavy dependency

    index = path / "model.safetensors.index.json"
    files = (
        sorted(set(json.loads(index.read_text())["weight_map"].values()))
        if index.is_file()
        else ["model.safetensors"]
    )
    state = {}
    for name in files:
        if not (path / name).is_file():
            raise FileNotFoundError(f"OpenVLA checkpoint {path}: missing {name}")
        with safe_open(str(path / name), framework="pt") as f:
            for k in f.keys():
                if keep is None or k.startswith(keep):
                    state[k] = f.get_tensor(k)
    return state


def _materialise_buffers(policy) -> None:
    """After building on the meta device and assigning weights: recompute the non-persistent buffers."""
    for name, module in list(policy.named_modules()):
        if type(module).__name__.endswith("RotaryEmbedding") and any(b.is_meta for b in module.buffers()):
            parent = policy.get_submodule(name.rsplit(".", 1)[0]) if "." in name else policy
            setattr(parent, name.rsplit(".", 1)[-1], type(module)(config=module.config))
        elif hasattr(module, "position_ids") and module.position_ids.is_meta:
            n = module.position_ids.shape[-1]
            module.register_buffer("position_ids", torch.arange(n).expand((1, -1)), persistent=False)


def load_openvla(source: str | os.PathLike, config: VLAConfig, unnorm_key: str | None = None):
    """A VLAPolicy from OpenVLA's HF checkpoint folder / hub id: tokenizer and LLM always; tower and
    projector too when `config.tower` is OpenVLA's own (dinosiglip), else the projector starts fresh
    at the new tower's width (DIFT-VLA). `unnorm_key` picks one of its datasets' action statistics."""
    from robot_dift.hub import resolve_source  # lazy: heavy dependency (huggingface_hub)
    from robot_dift.vla.model import VLAPolicy
    from robot_dift.vla.tokenizer import ActionNormalizer

    path = resolve_source(source, "OpenVLA checkpoint")
    meta = json.loads((path / "config.json").read_text())
    text = meta.get("text_config", {})
    arch = {
        k: text[k]
        for k in (
            "hidden_size",
            "intermediate_size",
            "num_hidden_layers",
            "num_attention_heads",
            "num_key_value_heads",
            "max_position_embeddings",
            "rms_norm_eps",
            "vocab_size",
        )
        if k in text
    }
    arch.setdefault("vocab_size", 32064)
    from robot_dift.vla.config import LLAMA2_7B

    config = config.replace(
        llm=LLMConfig(
            arch={**LLAMA2_7B, **arch},
            tokenizer=str(path),
            pad_to_multiple_of=meta.get("pad_to_multiple_of", 64),
        )
    )
    normalizer = None
    stats = meta.get("norm_stats") or {}
    if unnorm_key is not None:
        if unnorm_key not in stats:
            raise ValueError(
                f"unnorm_key={unnorm_key!r} is not in the checkpoint's norm_stats: {', '.join(stats)}"
            )
        normalizer = ActionNormalizer.from_dict(stats[unnorm_key]["action"])
    own = config.tower.kind == "dinosiglip"
    if own:
        with torch.device("meta"):
            policy = VLAPolicy(config, normalizer)
        # the tokenizer's vocabulary is the checkpoint's (<PAD> included): the meta LLM keeps its rows
        state = _read_safetensors(path)
        load_converted(policy, state, f"OpenVLA checkpoint {path}")
        _materialise_buffers(policy)
    else:
        policy = VLAPolicy(config, normalizer)
        state = _read_safetensors(path, keep=("language_model.",))
        load_converted(
            policy, state, f"OpenVLA checkpoint {path} (language model)", prefixes=("language_model.",)
        )
    return policy
