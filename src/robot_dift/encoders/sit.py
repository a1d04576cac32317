"""`sit`: SiT (Ma et al. 2024), a flow-matching diffusion transformer, used as a feature extractor.

SiT-XL/2 has DiT's architecture (patchified SD-VAE latent -> 28 adaLN-Zero transformer blocks
conditioned on time and class) trained with the linear interpolant instead of DDPM. Here it runs
as diffusers' `DiTTransformer2DModel`, and a SiT checkpoint (`SiT-XL-2-256x256.pt`, which shares
DiT's module names) is converted key by key (`convert_sit_checkpoint`).

    z0  = E(x) * 0.18215                        SiT's VAE (stabilityai/sd-vae-ft-ema), posterior mode
    x_t = t z0 + (1 - t) eps                    SiT's linear interpolant (`transport/path.py`, ICPlan:
                                                alpha_t = t on the data, sigma_t = 1 - t on the noise)
    B<i> = block_i(... block_0(patchify(x_t) + pos) ..., c),  c = t_emb(t) + y_emb(1000)

Conventions, as SiT's code has them (the SiT paper writes time the other way round):
- time runs from noise (t = 0) to data (t = 1); the model's timestep embedder receives this t in
  [0, 1] as it is (no x1000). Default t = 0.58: the signal-to-noise ratio of DIFT's t = 261 under
  SD's DDPM schedule (sqrt(abar_261 / (1 - abar_261)) = 1.38 = t / (1 - t)), so `sit` and `dift`
  see equally noisy latents.
- unconditional = the null class label 1000 (the classifier-free-guidance row of the table).
- time embedding: SiT (like DiT) uses exp(-ln(10^4) k / 128), k = 0..127, [cos, sin]; diffusers'
  DiT embedder is `Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=1)`, i.e. / 127 - a
  different sinusoid. `use_sit_time_embedding` sets the shift to 0 in every block, which
  reproduces SiT's embedding exactly (tests/test_encoders_sit.py checks block outputs against a
  reference SiT).

Maps `B<i>` are the outputs of transformer block i (0-based), tokens as the patch grid
(N, hidden, h/p, w/p); the default reads blocks at DINO's relative depths 2/5/8/11 of 12 (SiT-XL/2:
B5, B12, B20, B27), its native readout the last of them. Like `dift` it is stochastic: the noise
comes in as an argument (`noise_shape`: (N, n, c, h, w)), n draws averaged in one batched pass.
No Teacher; frozen in Stage II.

Sources (`source`):
- a SiT checkpoint file (`.pt`, the official one or train.py's "ema" weights) + `vae_source`
  (a VAE folder or hub id, default SiT's `stabilityai/sd-vae-ft-ema`);
- a folder (or hub id) holding `transformer/` (a DiTTransformer2DModel) and `vae/`, e.g. what
  `save_pretrained` writes; convert once with `SiTEncoder.build(...).save_pretrained(folder)`;
- None: random weights at `arch` (SiT model fields; default SiT-XL/2), with the VAE from
  `vae_source`, else the project's tiny random SD folder's VAE (CPU scale).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from diffusers import AutoencoderKL, DiTTransformer2DModel
from einops import rearrange

from robot_dift.backbone.latents import LatentEncoder
from robot_dift.backbone.sd import tiny_random_folder
from robot_dift.encoders.base import Encoder, EncoderConfig, EncoderOutput, check_images_unit
from robot_dift.hub import resolve_source

SIT_VAE = "stabilityai/sd-vae-ft-ema"  # SiT's train.py default (`--vae ema`)
SIT_LATENT_SCALE = 0.18215  # SiT's train.py / sample.py constant
SIT_CHECKPOINT = "SiT-XL-2-256x256.pt"  # the official release (willisma/SiT, download.py)
DIFT_SNR_TIME = 0.58  # t with t / (1 - t) = the SNR of DDPM t = 261 under SD's schedule (1.38)
# SiT's model fields (models.py, SiT.__init__ and SiT_models); SiT-XL/2 is the released checkpoint
SIT_XL_2 = dict(
    depth=28,
    hidden_size=1152,
    num_heads=16,
    patch_size=2,
    in_channels=4,
    learn_sigma=True,
    num_classes=1000,
    input_size=32,  # latent side (256 px / 8)
    class_dropout_prob=0.1,  # > 0: the label table has a null row (index num_classes)
)
HEADS_BY_WIDTH = {1152: 16, 1024: 16, 768: 12, 384: 6}  # SiT-XL / L / B / S
TINY_SIT = dict(depth=4, hidden_size=32, num_heads=2, patch_size=2, input_size=16)
ARCH_KEYS = tuple(SIT_XL_2)
TRANSFORMER_DIR, VAE_DIR = "transformer", "vae"


@dataclass(frozen=True)
class SiTConfig(EncoderConfig):
    NAMES = ("sit",)

    name: str = "sit"
    arch: dict[str, Any] | None = None  # SiT model fields (ARCH_KEYS) for random weights / a .pt's heads
    vae_source: str | None = None  # the VAE for a .pt checkpoint or random weights (None: see module doc)
    time: float = DIFT_SNR_TIME  # t in SiT's convention: 0 = noise, 1 = data
    ensemble_size: int = 1  # n noise draws averaged (like DIFT)
    class_label: int | None = None  # None: the null label (unconditional); else an ImageNet class
    early_stop: bool = True  # stop after the deepest requested block

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.time <= 1.0:
            raise ValueError(f"time={self.time} must lie in [0, 1] (SiT: 0 = noise, 1 = data)")
        if self.ensemble_size < 1:
            raise ValueError(f"ensemble_size={self.ensemble_size} must be >= 1")
        if self.maps is not None:
            bad = [m for m in self.maps if not re.fullmatch(r"B\d+", m)]
            if bad:
                raise ValueError(f"sit maps are block outputs B<i>; got {bad}")
        unknown = sorted(set(self.arch or {}) - set(ARCH_KEYS))
        if unknown:
            raise ValueError(f"arch has unknown SiT fields {unknown}; allowed: {', '.join(ARCH_KEYS)}")


# -- the SiT -> diffusers mapping ----------------------------------------------------------------


def dit_config(arch: Mapping[str, Any]) -> dict[str, Any]:
    """SiT model fields -> `DiTTransformer2DModel` config (the layout of SiT's models.py)."""
    a = {**SIT_XL_2, **arch}
    if a["hidden_size"] % a["num_heads"]:
        raise ValueError(f"hidden_size={a['hidden_size']} must be divisible by num_heads={a['num_heads']}")
    if a["input_size"] % a["patch_size"]:
        raise ValueError(f"input_size={a['input_size']} must be divisible by patch_size={a['patch_size']}")
    if a["class_dropout_prob"] <= 0:
        raise ValueError("class_dropout_prob must be > 0: the null label (unconditional) needs its table row")
    return dict(
        num_attention_heads=a["num_heads"],
        attention_head_dim=a["hidden_size"] // a["num_heads"],
        in_channels=a["in_channels"],
        out_channels=a["in_channels"] * (2 if a["learn_sigma"] else 1),
        num_layers=a["depth"],
        sample_size=a["input_size"],
        patch_size=a["patch_size"],
        num_embeds_ada_norm=a["num_classes"],
        activation_fn="gelu-approximate",  # SiT's Mlp: GELU(approximate="tanh")
        norm_type="ada_norm_zero",
        norm_elementwise_affine=False,
        norm_eps=1e-6,  # SiT's LayerNorms (diffusers' default 1e-5 would be a small mismatch)
        attention_bias=True,  # qkv_bias=True
    )


def convert_sit_checkpoint(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A SiT (or DiT) state dict -> the `DiTTransformer2DModel` state dict of the same model.

    | SiT key (models.py)                   | diffusers key (DiTTransformer2DModel)                    |
    |---------------------------------------|----------------------------------------------------------|
    | x_embedder.proj.{weight,bias}         | pos_embed.proj.{weight,bias}                             |
    | pos_embed (1, T, C), fixed sin-cos    | dropped: PatchEmbed rebuilds the same table (a buffer)   |
    | t_embedder.mlp.0.*                    | transformer_blocks.{i}.norm1.emb.timestep_embedder.linear_1.* (every i) |
    | t_embedder.mlp.2.*                    | transformer_blocks.{i}.norm1.emb.timestep_embedder.linear_2.* (every i) |
    | y_embedder.embedding_table.weight     | transformer_blocks.{i}.norm1.emb.class_embedder.embedding_table.weight (every i) |
    | blocks.{i}.adaLN_modulation.1.*       | transformer_blocks.{i}.norm1.linear.* (same 6-way chunk order) |
    | blocks.{i}.attn.qkv.weight (3C, C)    | transformer_blocks.{i}.attn1.to_q / to_k / to_v.weight (rows split in 3) |
    | blocks.{i}.attn.qkv.bias (3C,)        | transformer_blocks.{i}.attn1.to_q / to_k / to_v.bias     |
    | blocks.{i}.attn.proj.*                | transformer_blocks.{i}.attn1.to_out.0.*                  |
    | blocks.{i}.mlp.fc1.*                  | transformer_blocks.{i}.ff.net.0.proj.*                   |
    | blocks.{i}.mlp.fc2.*                  | transformer_blocks.{i}.ff.net.2.*                        |
    | final_layer.adaLN_modulation.1.*      | proj_out_1.* (shift, scale)                              |
    | final_layer.linear.*                  | proj_out_2.*                                             |

    diffusers keeps one copy of the time/label embedders per block (block 0's also conditions the
    final layer), so SiT's single embedders are copied into every block. The norms have no weights
    (elementwise_affine=False). A key this table does not cover raises.
    """
    sd = dict(state_dict)
    depth = 1 + max((int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k))), default=-1)
    if depth == 0:
        raise ValueError("not a SiT/DiT state dict: no blocks.<i>.* keys")
    out: dict[str, torch.Tensor] = {}
    used: set[str] = set()

    def take(key: str) -> torch.Tensor:
        if key not in sd:
            raise KeyError(f"SiT state dict lacks {key!r}")
        used.add(key)
        return sd[key]

    for p in ("weight", "bias"):
        out[f"pos_embed.proj.{p}"] = take(f"x_embedder.proj.{p}")
        out[f"proj_out_1.{p}"] = take(f"final_layer.adaLN_modulation.1.{p}")
        out[f"proj_out_2.{p}"] = take(f"final_layer.linear.{p}")
    if "pos_embed" in sd:
        used.add("pos_embed")
    embed = {
        "timestep_embedder.linear_1.weight": take("t_embedder.mlp.0.weight"),
        "timestep_embedder.linear_1.bias": take("t_embedder.mlp.0.bias"),
        "timestep_embedder.linear_2.weight": take("t_embedder.mlp.2.weight"),
        "timestep_embedder.linear_2.bias": take("t_embedder.mlp.2.bias"),
        "class_embedder.embedding_table.weight": take("y_embedder.embedding_table.weight"),
    }
    for i in range(depth):
        src, dst = f"blocks.{i}.", f"transformer_blocks.{i}."
        for k, v in embed.items():
            out[f"{dst}norm1.emb.{k}"] = v.clone()
        for p in ("weight", "bias"):
            out[f"{dst}norm1.linear.{p}"] = take(f"{src}adaLN_modulation.1.{p}")
            q, k, v = take(f"{src}attn.qkv.{p}").chunk(3, dim=0)
            out[f"{dst}attn1.to_q.{p}"], out[f"{dst}attn1.to_k.{p}"], out[f"{dst}attn1.to_v.{p}"] = q, k, v
            out[f"{dst}attn1.to_out.0.{p}"] = take(f"{src}attn.proj.{p}")
            out[f"{dst}ff.net.0.proj.{p}"] = take(f"{src}mlp.fc1.{p}")
            out[f"{dst}ff.net.2.{p}"] = take(f"{src}mlp.fc2.{p}")
    left = sorted(set(sd) - used)
    if left:
        raise ValueError(f"SiT state dict has keys the conversion does not map: {left[:8]}")
    return {k: v.contiguous() for k, v in out.items()}


def sit_arch_from_state_dict(
    state_dict: Mapping[str, torch.Tensor], overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """SiT model fields read off a checkpoint's shapes (num_heads is not in the shapes: from
    `overrides`, else the released widths' head counts)."""
    proj = state_dict["x_embedder.proj.weight"]  # (C, c, p, p)
    hidden, in_channels, patch = int(proj.shape[0]), int(proj.shape[1]), int(proj.shape[-1])
    out = int(state_dict["final_layer.linear.weight"].shape[0]) // patch**2
    depth = 1 + max(int(m.group(1)) for k in state_dict if (m := re.match(r"blocks\.(\d+)\.", k)))
    arch = dict(
        depth=depth,
        hidden_size=hidden,
        patch_size=patch,
        in_channels=in_channels,
        learn_sigma=out == 2 * in_channels,
        num_classes=int(state_dict["y_embedder.embedding_table.weight"].shape[0]) - 1,
    )
    if "pos_embed" in state_dict:
        arch["input_size"] = int(round(state_dict["pos_embed"].shape[1] ** 0.5)) * patch
    arch.update(overrides or {})
    if "num_heads" not in arch:
        if hidden not in HEADS_BY_WIDTH:
            raise ValueError(
                f"a SiT of width {hidden} is not a released size: give arch={{'num_heads': ...}}"
            )
        arch["num_heads"] = HEADS_BY_WIDTH[hidden]
    return arch


def use_sit_time_embedding(transformer: DiTTransformer2DModel) -> DiTTransformer2DModel:
    """Make every block's sinusoid SiT's / DiT's: exp(-ln(1e4) k / half), not diffusers' / (half - 1)."""
    for block in transformer.transformer_blocks:
        block.norm1.emb.time_proj.downscale_freq_shift = 0
    return transformer


def load_sit_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A SiT checkpoint file: the official state dict, or train.py's checkpoint (its "ema" weights)."""
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as err:  # train.py checkpoints also pickle their argparse args
        raise ValueError(
            f"{str(path)!r} cannot be read as plain tensors ({type(err).__name__}); for a train.py checkpoint "
            "save its weights alone first: torch.save(torch.load(p, weights_only=False)['ema'], 'sit_ema.pt')"
        ) from None
    if isinstance(ckpt, Mapping) and "ema" in ckpt:
        ckpt = ckpt["ema"]
    if not isinstance(ckpt, Mapping) or "x_embedder.proj.weight" not in ckpt:
        raise ValueError(f"{str(path)!r} is not a SiT checkpoint (no x_embedder.proj.weight)")
    return dict(ckpt)


def _vae_folder(path: Path) -> Path:
    """A VAE folder itself, or the vae/ of a diffusers pipeline folder."""
    return path / VAE_DIR if (path / VAE_DIR / "config.json").is_file() else path


def _check_dit_folder(path: Path) -> None:
    problems = []
    for sub in (TRANSFORMER_DIR, VAE_DIR):
        folder = path / sub
        if not (folder / "config.json").is_file():
            problems.append(f"{sub}/config.json")
        if not any(folder.glob("diffusion_pytorch_model*.safetensors")) and not any(folder.glob("*.bin")):
            problems.append(f"{sub}/<weights> (diffusion_pytorch_model.safetensors)")
    if problems:
        raise FileNotFoundError(
            f"sit folder {str(path)!r} is incomplete; missing: {', '.join(problems)}. Expected transformer/ "
            f"(DiTTransformer2DModel) and vae/, as `save_pretrained` writes them, or pass a SiT .pt checkpoint"
        )


def _tiny_vae_source() -> str:
    # CPU scale: the same tiny random VAE as the other latent encoders (robot-dift, dift)

    return str(tiny_random_folder() / VAE_DIR)


def _load_vae(source: str | None, torch_dtype: torch.dtype | None) -> AutoencoderKL:
    path = _vae_folder(resolve_source(source or _tiny_vae_source(), "sit VAE"))
    kwargs = {"torch_dtype": torch_dtype} if torch_dtype is not None else {}
    return AutoencoderKL.from_pretrained(str(path), **kwargs)


# -- the encoder ------------------------------------------------------------------------------------


class SiTEncoder(Encoder):
    inputs_cacheable = True  # the frozen VAE's z0

    def __init__(self, transformer: DiTTransformer2DModel, vae: AutoencoderKL, config: SiTConfig):
        super().__init__()
        self.config = config
        self.transformer = use_sit_time_embedding(transformer).eval().requires_grad_(False)
        self.latents = LatentEncoder(vae)
        self.latents.scaling_factor = SIT_LATENT_SCALE  # SiT scales by the constant, whatever the VAE says
        self.patch_size = int(transformer.config.patch_size)
        self.depth = int(transformer.config.num_layers)
        self.hidden = int(transformer.inner_dim)
        self.num_classes = int(transformer.config.num_embeds_ada_norm)
        label = self.num_classes if config.class_label is None else config.class_label
        if not 0 <= label <= self.num_classes:
            raise ValueError(
                f"class_label={config.class_label} must be in [0, {self.num_classes}] ({self.num_classes}: the null label)"
            )
        self.label = int(label)
        self.input_size = int(config.input_size or 256)
        f = self.latents.downsample_factor
        if self.input_size % (f * self.patch_size):
            raise ValueError(
                f"input_size={self.input_size} must be divisible by the VAE factor x patch size {f * self.patch_size}"
            )
        fractions = (round(i * (self.depth - 1) / 11) for i in (2, 5, 8, 11))  # DINO's L2/L5/L8/L11 of 12
        self.default_maps = tuple(dict.fromkeys(f"B{i}" for i in fractions))
        self.native_map = self.default_maps[-1]

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def build(cls, config: SiTConfig, torch_dtype: torch.dtype | None = None) -> SiTEncoder:
        kwargs = {"torch_dtype": torch_dtype} if torch_dtype is not None else {}
        if config.source is None:  # random weights at `arch`
            transformer = DiTTransformer2DModel(**dit_config(config.arch or {}))
            if torch_dtype is not None:
                transformer = transformer.to(torch_dtype)
            return cls(transformer, _load_vae(config.vae_source, torch_dtype), config)
        path = resolve_source(config.source, "sit weights")
        if path.is_file():  # a SiT checkpoint (.pt)
            state = load_sit_state_dict(path)
            transformer = DiTTransformer2DModel(**dit_config(sit_arch_from_state_dict(state, config.arch)))
            transformer.load_state_dict(convert_sit_checkpoint(state), strict=True)
            if torch_dtype is not None:
                transformer = transformer.to(torch_dtype)
            vae_source = config.vae_source or SIT_VAE
            return cls(transformer, _load_vae(vae_source, torch_dtype), config)
        _check_dit_folder(path)  # transformer/ + vae/ (an export, or a converted pipeline)
        transformer = DiTTransformer2DModel.from_pretrained(str(path / TRANSFORMER_DIR), **kwargs)
        vae = AutoencoderKL.from_pretrained(str(path / VAE_DIR), **kwargs)
        return cls(transformer, vae, config)

    def save_weights(self, path: Path) -> None:
        self.transformer.save_pretrained(path / TRANSFORMER_DIR)
        self.latents.vae.save_pretrained(path / VAE_DIR)

    # -- interface -------------------------------------------------------------------------------
    @property
    def stochastic(self) -> bool:
        return self.config.time < 1.0  # t = 1 is the clean latent

    def map_channels(self) -> dict[str, int]:
        return {f"B{i}": self.hidden for i in range(self.depth)}

    def input_fingerprint_module(self):
        return self.latents

    def compile_for_inference(self, mode: str) -> None:
        super().compile_for_inference(mode)
        self.latents.vae.encoder.compile(mode=mode)  # the VAE's convolutional encoder on its own

    def encode_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) float [0, 1] -> z0 = mode(E(x)) * 0.18215, (N, 4, S/8, S/8), no grad."""
        check_images_unit(images)
        return self.latents(images, "0_1")

    def noise_shape(self, inputs: torch.Tensor) -> tuple[int, ...] | None:
        """(N, n, c, h, w): n draws of eps per image."""
        if not self.stochastic:
            return None
        return self.ensemble_noise_shape(inputs, self.config.ensemble_size)

    def forward_inputs(
        self,
        inputs: torch.Tensor,
        texts: Sequence[str] | None = None,
        maps: Sequence[str] | None = None,
        noise: torch.Tensor | None = None,
    ) -> EncoderOutput:
        """Latents z0 (N, c, h, w) (+ noise (N, n, c, h, w)) -> {B<i>: (N, C, h/p, w/p)}; texts ignored."""
        maps = self.check_maps(maps or self.maps)
        z0 = inputs
        b, n = z0.shape[0], self.config.ensemble_size if self.stochastic else 1
        if self.stochastic:
            t = self.config.time  # x_t = alpha_t z0 + sigma_t eps, alpha_t = t, sigma_t = 1 - t
            x = t * z0.repeat_interleave(n, 0) + (1 - t) * self.flat_noise(z0, noise)  # (N n, c, h, w)
        else:
            x = z0  # t = 1: the data end
        dtype = self.transformer.dtype
        timestep = torch.full((b * n,), self.config.time, device=z0.device, dtype=torch.float32)  # (N n,)
        label = torch.full((b * n,), self.label, device=z0.device, dtype=torch.long)  # (N n,) null: 1000
        deepest = max(int(m[1:]) for m in maps) if self.config.early_stop else self.depth - 1
        g = x.shape[-1] // self.patch_size
        out: dict[str, torch.Tensor] = {}
        with torch.no_grad():
            tokens = self.transformer.pos_embed(x.to(dtype))  # (N n, T, C), + fixed sin-cos positions
            for i, block in enumerate(self.transformer.transformer_blocks[: deepest + 1]):
                tokens = block(tokens, timestep=timestep, class_labels=label)  # (N n, T, C)
                if f"B{i}" in maps:
                    out[f"B{i}"] = rearrange(tokens, "(b n) (h w) c -> b n c h w", n=n, w=g).mean(1)
        return EncoderOutput({m: out[m] for m in maps}, inputs=z0)
