"""`sit`: the SiT -> diffusers conversion against a reference SiT forward, the interpolant, the loaders."""

import argparse
import copy
import math
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from diffusers import DiTTransformer2DModel
from diffusers.models.embeddings import Timesteps
from torch import nn

from robot_dift.encoders import build_encoder, get_spec
from robot_dift.encoders.sit import (
    SiTConfig,
    SiTEncoder,
    convert_sit_checkpoint,
    dit_config,
    sit_arch_from_state_dict,
    use_sit_time_embedding,
)
from robot_dift.hub import WeightsUnavailableError

# -- a reference SiT, written from SiT's models.py layout (module names are what the checkpoint holds) --


def sit_time_embedding(t, dim=256, max_period=10000):
    """SiT's TimestepEmbedder.timestep_embedding: [cos, sin] of t * exp(-ln(P) k / half)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    args = t[:, None].float() * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def sincos_2d(dim, grid):
    """MAE's 2D sin-cos table (as SiT initialises its fixed pos_embed), in float64 numpy."""

    def one_d(d, pos):
        omega = 1.0 / 10000 ** (np.arange(d // 2, dtype=np.float64) / (d / 2.0))
        out = np.einsum("m,d->md", pos.reshape(-1), omega)
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    gw, gh = np.meshgrid(np.arange(grid, dtype=np.float32), np.arange(grid, dtype=np.float32))
    return np.concatenate([one_d(dim // 2, gw), one_d(dim // 2, gh)], axis=1)  # (grid^2, dim)


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class RefAttention(nn.Module):  # timm's Attention with qkv_bias=True
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        attn = (q @ k.transpose(-2, -1) * (c // self.heads) ** -0.5).softmax(-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, c))


class RefMlp(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class RefBlock(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = RefAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = RefMlp(dim)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x, c):
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_modulation(c).chunk(6, 1)
        x = x + gate_msa.unsqueeze(1) * self.attn(modulate(self.norm1(x), shift_msa, scale_msa))
        return x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))


class RefSiT(nn.Module):
    def __init__(self, input_size=8, patch=2, in_channels=4, dim=32, depth=3, heads=2, num_classes=10):
        super().__init__()
        self.patch, self.out_channels = patch, 2 * in_channels  # learn_sigma
        self.x_embedder = nn.Module()
        self.x_embedder.proj = nn.Conv2d(in_channels, dim, patch, patch)
        self.t_embedder = nn.Module()
        self.t_embedder.mlp = nn.Sequential(nn.Linear(256, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.y_embedder = nn.Module()
        self.y_embedder.embedding_table = nn.Embedding(num_classes + 1, dim)  # + the null (CFG) row
        self.blocks = nn.ModuleList(RefBlock(dim, heads) for _ in range(depth))
        self.final_layer = nn.Module()
        self.final_layer.norm_final = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.final_layer.linear = nn.Linear(dim, patch * patch * self.out_channels)
        self.final_layer.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        with torch.no_grad():  # random everywhere (SiT zero-inits adaLN: too weak a test)
            for p in self.parameters():
                p.normal_(0, 0.15)
        table = torch.from_numpy(sincos_2d(dim, input_size // patch)).float()[None]
        self.pos_embed = nn.Parameter(table, requires_grad=False)

    def forward(self, x, t, y):
        """-> (the model output (N, 2c, H, W), [block_i output (N, T, C)])."""
        h = self.x_embedder.proj(x).flatten(2).transpose(1, 2) + self.pos_embed
        c = self.t_embedder.mlp(sit_time_embedding(t).to(x.dtype)) + self.y_embedder.embedding_table(y)
        taps = []
        for block in self.blocks:
            h = block(h, c)
            taps.append(h)
        shift, scale = self.final_layer.adaLN_modulation(c).chunk(2, dim=1)
        h = self.final_layer.linear(modulate(self.final_layer.norm_final(h), shift, scale))
        g, p, o = int(h.shape[1] ** 0.5), self.patch, self.out_channels
        h = torch.einsum("nhwpqc->nchpwq", h.reshape(-1, g, g, p, p, o))
        return h.reshape(-1, o, g * p, g * p), taps


REF_ARCH = dict(depth=3, hidden_size=32, num_heads=2, patch_size=2, input_size=8, num_classes=10)


@pytest.fixture(scope="module")
def ref():
    torch.manual_seed(0)
    return RefSiT().eval()


def _converted(ref, fix_time=True):
    model = DiTTransformer2DModel(**dit_config(sit_arch_from_state_dict(ref.state_dict(), {"num_heads": 2})))
    model.load_state_dict(convert_sit_checkpoint(ref.state_dict()), strict=True)
    return use_sit_time_embedding(model).eval() if fix_time else model.eval()


def _encoder(transformer, tiny_components, **fields):
    return SiTEncoder(transformer, tiny_components.vae, SiTConfig(input_size=64, **fields))


def test_arch_read_off_the_checkpoint(ref):
    with pytest.raises(ValueError, match="width 32 is not a released size"):
        sit_arch_from_state_dict(ref.state_dict())  # the head count is not in the shapes
    arch = sit_arch_from_state_dict(ref.state_dict(), {"num_heads": 2})
    assert arch == {**REF_ARCH, "in_channels": 4, "learn_sigma": True}


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 1e-4)])
def test_converted_model_reproduces_the_reference_sit_block_by_block(ref, tiny_components, dtype, tol):
    ref = copy.deepcopy(ref).to(dtype)
    transformer = _converted(ref).to(dtype)
    torch.testing.assert_close(transformer.pos_embed.pos_embed.to(dtype), ref.pos_embed, atol=1e-6, rtol=0)
    encoder = _encoder(transformer, tiny_components, time=0.3)
    g = torch.Generator().manual_seed(1)
    z0 = torch.randn(2, 4, 8, 8, generator=g, dtype=dtype)
    eps = torch.randn(2, 1, 4, 8, 8, generator=g, dtype=dtype)
    x_t = 0.3 * z0 + 0.7 * eps[:, 0]
    t, y = torch.full((2,), 0.3), torch.full((2,), 10)  # null label = num_classes
    with torch.no_grad():
        out_ref, taps = ref(x_t, t, y)
        maps = encoder.forward_inputs(z0, maps=("B0", "B1", "B2"), noise=eps).maps
        out = transformer(x_t, timestep=t, class_labels=y).sample
    scale = max(float(tap.abs().max()) for tap in taps)
    diffs = {}
    for i, tap in enumerate(taps):
        expected = tap.transpose(1, 2).reshape(2, 32, 4, 4)  # tokens on the 4 x 4 patch grid
        diffs[f"B{i}"] = float((maps[f"B{i}"] - expected).abs().max())
    diffs["output"] = float((out - out_ref).abs().max())  # final layer and unpatchify too
    print(f"{dtype}: max |diffusers - reference SiT| = {diffs} (activations up to {scale:.2f})")
    assert max(diffs.values()) < tol * max(scale, 1.0), diffs


def test_diffusers_dit_time_embedding_differs_from_sits_unless_shifted(ref):
    t = torch.tensor([0.0, 0.3, 0.58, 1.0, 261.0])
    torch.testing.assert_close(Timesteps(256, True, 0)(t), sit_time_embedding(t))
    assert not torch.allclose(Timesteps(256, True, 1)(t), sit_time_embedding(t), atol=1e-3)
    # diffusers' DiT as built: the embedder shift is 1; the unfixed converted model drifts from SiT
    raw, fixed = _converted(ref, fix_time=False), _converted(ref)
    assert raw.transformer_blocks[0].norm1.emb.time_proj.downscale_freq_shift == 1
    x, t, y = torch.randn(1, 4, 8, 8), torch.full((1,), 0.7), torch.full((1,), 10)
    with torch.no_grad():
        gap = (raw(x, timestep=t, class_labels=y).sample - fixed(x, timestep=t, class_labels=y).sample).abs()
    assert float(gap.max()) > 1e-3


def test_conversion_rejects_unknown_and_missing_keys(ref):
    sd = ref.state_dict()
    with pytest.raises(ValueError, match="does not map.*extra.weight"):
        convert_sit_checkpoint({**sd, "extra.weight": torch.zeros(1)})
    with pytest.raises(KeyError, match="blocks.1.mlp.fc2.bias"):
        convert_sit_checkpoint({k: v for k, v in sd.items() if k != "blocks.1.mlp.fc2.bias"})
    with pytest.raises(ValueError, match="no blocks"):
        convert_sit_checkpoint({"x_embedder.proj.weight": torch.zeros(1)})


def test_input_is_the_linear_interpolant_at_t_with_the_null_label(ref, tiny_components):
    encoder = _encoder(_converted(ref), tiny_components, time=0.58)
    seen = {}
    handle = encoder.transformer.pos_embed.register_forward_pre_hook(lambda m, args: seen.update(x=args[0]))
    block = encoder.transformer.transformer_blocks[0]
    hook2 = block.register_forward_pre_hook(lambda m, a, kw: seen.update(**kw), with_kwargs=True)
    z0, eps = torch.randn(2, 4, 8, 8), torch.randn(2, 1, 4, 8, 8)
    encoder.forward_inputs(z0, maps=("B0",), noise=eps)
    handle.remove(), hook2.remove()
    torch.testing.assert_close(seen["x"], 0.58 * z0 + 0.42 * eps[:, 0])  # alpha_t = t (data), sigma_t = 1 - t
    assert seen["timestep"].tolist() == pytest.approx([0.58, 0.58])  # t in [0, 1], as SiT's model sees it
    assert seen["class_labels"].tolist() == [10, 10]


def test_noise_changes_maps_and_the_ensemble_averages_single_passes(ref, tiny_components):
    transformer = _converted(ref)
    one = _encoder(transformer, tiny_components)
    three = _encoder(transformer, tiny_components, ensemble_size=3)
    z0 = torch.randn(2, 4, 8, 8)
    eps = torch.randn(three.noise_shape(z0))  # (2, 3, 4, 8, 8)
    assert one.noise_shape(z0) == (2, 1, 4, 8, 8) and one.stochastic
    a = one.forward_inputs(z0, noise=eps[:, :1]).maps
    b = one.forward_inputs(z0, noise=eps[:, :1]).maps
    c = one.forward_inputs(z0, noise=eps[:, 1:2]).maps
    assert all(torch.equal(a[k], b[k]) for k in a)  # the same noise: the same maps
    assert not torch.allclose(a["B2"], c["B2"])  # other noise: other maps
    singles = [one.forward_inputs(z0, noise=eps[:, j : j + 1]).maps["B2"] for j in range(3)]
    torch.testing.assert_close(three.forward_inputs(z0, noise=eps).maps["B2"], torch.stack(singles).mean(0))
    with pytest.raises(ValueError, match=r"noise of shape \(2, 3, 4, 8, 8\)"):
        three.forward_inputs(z0, noise=eps[:, :1])


def test_time_one_is_the_clean_latent_and_deterministic(ref, tiny_components):
    encoder = _encoder(_converted(ref), tiny_components, time=1.0)
    z0 = torch.randn(2, 4, 8, 8)
    assert not encoder.stochastic and encoder.noise_shape(z0) is None
    a, b = encoder.forward_inputs(z0).maps, encoder.forward_inputs(z0).maps
    assert list(a) == ["B0", "B1", "B2"] and all(torch.equal(a[k], b[k]) for k in a)
    assert encoder.freeze().maps_cacheable


def test_default_maps_follow_dinos_relative_depths(tiny_components):
    with torch.device("meta"):
        xl = DiTTransformer2DModel(**dit_config({}))  # SiT-XL/2: 28 blocks of width 1152
    encoder = SiTEncoder(xl, tiny_components.vae, SiTConfig())
    spec = get_spec("sit")
    assert encoder.default_maps == spec.default_maps == ("B5", "B12", "B20", "B27")  # L2/L5/L8/L11 of 12
    assert encoder.native_map == "B27" and encoder.map_channels() == spec.channels()


def test_pt_checkpoint_loads_and_export_round_trips(ref, tiny_folder, tmp_path):
    ckpt = tmp_path / "SiT-tiny.pt"
    torch.save({"ema": ref.state_dict(), "opt": {}}, ckpt)  # train.py's layout, args left out
    config = SiTConfig(source=str(ckpt), vae_source=str(tiny_folder), arch={"num_heads": 2}, input_size=32)
    encoder = build_encoder(config)
    assert encoder.depth == 3 and encoder.num_classes == 10 and encoder.label == 10
    images = torch.rand(2, 3, 32, 32)
    z0 = encoder.encode_inputs(images)  # tiny VAE: factor 4 -> (2, 4, 8, 8)
    eps = torch.randn(encoder.noise_shape(z0))
    maps = encoder.forward_inputs(z0, noise=eps).maps
    with torch.no_grad():
        _, taps = ref(0.58 * z0 + 0.42 * eps[:, 0], torch.full((2,), 0.58), torch.full((2,), 10))
    expected = taps[2].transpose(1, 2).reshape(2, 32, 4, 4)
    torch.testing.assert_close(maps["B2"], expected, atol=1e-5 * float(expected.abs().max()), rtol=1e-4)

    encoder.save_pretrained(tmp_path / "export")
    assert (tmp_path / "export" / "transformer" / "config.json").is_file()
    again = build_encoder(config.replace(source=str(tmp_path / "export")))  # the folder's vae/ wins
    assert all(torch.equal(m, again.forward_inputs(z0, noise=eps).maps[k]) for k, m in maps.items())
    assert torch.equal(again.encode_inputs(images), z0)


def test_checkpoint_and_folder_errors(ref, tmp_path):
    bad = tmp_path / "train.pt"
    torch.save({"ema": ref.state_dict(), "args": argparse.Namespace(model="SiT-XL/2")}, bad)
    with pytest.raises(ValueError, match=r"torch.save\(torch.load"):
        build_encoder(SiTConfig(source=str(bad)))
    torch.save({"weight": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a SiT checkpoint"):
        build_encoder(SiTConfig(source=str(tmp_path / "other.pt")))
    (tmp_path / "half" / "transformer").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="transformer/config.json.*vae/config.json"):
        build_encoder(SiTConfig(source=str(tmp_path / "half")))
    with pytest.raises(WeightsUnavailableError, match="does not exist"):
        build_encoder(SiTConfig(source=str(tmp_path / "nowhere")))
    start = time.monotonic()
    with pytest.raises(WeightsUnavailableError, match="HF_HUB_OFFLINE=1"):
        build_encoder(SiTConfig(source="nobody-has/sit-xl-2"))
    assert time.monotonic() - start < 5  # no network attempt


def test_config_validation():
    with pytest.raises(ValueError, match=r"time=1.5 must lie in \[0, 1\]"):
        SiTConfig(time=1.5)
    with pytest.raises(ValueError, match="ensemble_size=0"):
        SiTConfig(ensemble_size=0)
    with pytest.raises(ValueError, match="block outputs B<i>"):
        SiTConfig(maps=("L2",))
    with pytest.raises(ValueError, match="unknown SiT fields \\['width'\\]"):
        SiTConfig(arch={"width": 3})
    with pytest.raises(ValueError, match="divisible by num_heads"):
        dit_config({"hidden_size": 30, "num_heads": 4})


def test_tiny_registry_build_and_errors(tiny_components):
    encoder = build_encoder(get_spec("sit").config("tiny"))
    assert encoder.maps == ("B1", "B2", "B3") and encoder.native_map == "B3"
    with pytest.raises(ValueError, match="class_label=1001"):
        SiTEncoder(encoder.transformer, tiny_components.vae, SiTConfig(class_label=1001))
    with pytest.raises(ValueError, match="input_size=60 must be divisible by the VAE factor x patch size 8"):
        SiTEncoder(encoder.transformer, tiny_components.vae, SiTConfig(input_size=60))
    with pytest.raises(ValueError, match="B9"):
        encoder.forward_inputs(torch.zeros(1, 4, 16, 16), maps=("B9",), noise=torch.zeros(1, 1, 4, 16, 16))
