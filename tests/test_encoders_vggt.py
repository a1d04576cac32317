"""`vggt` / `fastvggt`: the named error without the package, and the adapter's code path against a stand-in
`vggt.models.aggregator` module that mimics the authors' Aggregator (its inputs and output shapes)."""

import json
import sys
import time
import types

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from robot_dift.encoders import build_encoder, get_spec, load_encoder
from robot_dift.encoders.registry import describe
from robot_dift.encoders.vggt import DPT_LAYERS, EncoderUnavailableError, VGGTConfig
from robot_dift.hub import WeightsUnavailableError

RESNET_MEAN, RESNET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


class FakeAggregator(nn.Module):
    """VGGT's Aggregator contract: images (B, S, 3, H, W) in [0, 1] -> ([(B, S, P, 2C)] per block,
    patch_start_idx), P = 1 camera + R register + (H/p)(W/p) patch tokens; frame blocks act per image,
    global blocks across the S images of a sequence."""

    def __init__(self, img_size=518, patch_size=14, embed_dim=1024, depth=24, num_heads=16, **kwargs):
        super().__init__()
        registers = kwargs.pop("num_register_tokens", 4)
        kwargs.pop("patch_embed", None)
        assert not kwargs, f"unexpected Aggregator arguments {kwargs}"
        self.patch_embed = nn.Conv2d(3, embed_dim, patch_size, patch_size)
        self.frame_blocks = nn.ModuleList(nn.Linear(embed_dim, embed_dim) for _ in range(depth))
        self.global_blocks = nn.ModuleList(nn.Linear(embed_dim, embed_dim) for _ in range(depth))
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.randn(1, 2, registers, embed_dim))
        self.patch_start_idx = 1 + registers
        self.depth, self.patch_size = depth, patch_size
        self.register_buffer("_mean", torch.tensor(RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)
        self.seen = []

    def special(self, token, b, s):  # the first frame's token, then the others'
        return torch.cat(
            [token[:, :1].expand(b, 1, -1, -1), token[:, 1:].expand(b, s - 1, -1, -1)], 1
        ).flatten(0, 1)

    def run(self, images):
        self.seen.append(images)
        b, s, _, h, w = images.shape
        x = ((images - self._mean) / self._std).flatten(0, 1)
        patches = self.patch_embed(x).flatten(2).transpose(1, 2)  # (B S, g g, C)
        tokens = torch.cat(
            [self.special(self.camera_token, b, s), self.special(self.register_token, b, s), patches], 1
        )
        p, c = tokens.shape[1:]
        out = []
        for frame, glob in zip(self.frame_blocks, self.global_blocks, strict=True):
            tokens = tokens + torch.tanh(frame(tokens))  # frame attention: within each image
            f = tokens.view(b, s, p, c)
            seq = tokens.view(b, s * p, c)
            seq = seq + torch.tanh(glob(seq)).mean(1, keepdim=True)  # global attention: across the sequence
            g = seq.view(b, s, p, c)
            tokens = seq.view(b * s, p, c)
            out.append(torch.cat([f, g], dim=-1))  # (B, S, P, 2C)
        return out

    def forward(self, images):
        return self.run(images), self.patch_start_idx


class FakeMergingAttention(nn.Module):
    def __init__(self):
        super().__init__()
        self.patch_width, self.patch_height = 37, 28  # FastVGGT's defaults, updated per input size


class FakeFastAggregator(FakeAggregator):
    """FastVGGT's fork: a `merging` argument, attention that must know the patch grid, and only the
    DPT layers (4, 11, 17, 23) returned."""

    def __init__(self, img_size=518, patch_size=14, embed_dim=1024, merging=0, **kwargs):
        super().__init__(img_size, patch_size, embed_dim, **kwargs)
        self.merging = merging
        self.attn = FakeMergingAttention()

    def forward(self, images):
        g = images.shape[-1] // self.patch_size
        assert (self.attn.patch_width, self.attn.patch_height) == (g, g), (
            "update_patch_dimensions not applied"
        )
        out = self.run(images.to(torch.bfloat16))  # FastVGGT computes in bf16 whatever it is given
        return [out[k] for k in DPT_LAYERS], self.patch_start_idx


def _install(monkeypatch, aggregator_class):
    root, models, module = (types.ModuleType(n) for n in ("vggt", "vggt.models", "vggt.models.aggregator"))
    module.Aggregator = aggregator_class
    root.models, models.aggregator = models, module
    for name, mod in (("vggt", root), ("vggt.models", models), ("vggt.models.aggregator", module)):
        monkeypatch.setitem(sys.modules, name, mod)


@pytest.fixture
def fake_vggt(monkeypatch):
    _install(monkeypatch, FakeAggregator)


@pytest.fixture
def fake_fastvggt(monkeypatch):
    _install(monkeypatch, FakeFastAggregator)


def _images(n=4, size=64, seed=0):
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed))


def _tiny(name="vggt", **fields):
    torch.manual_seed(0)
    return build_encoder(get_spec(name).config("tiny", **fields))


@pytest.mark.parametrize(
    "name, install",
    [
        ("vggt", "pip install git\\+https://github.com/facebookresearch/vggt"),
        ("fastvggt", "git clone https://github.com/mystorm16/FastVGGT"),
    ],
)
def test_without_the_package_building_names_what_to_install(monkeypatch, name, install):
    monkeypatch.setitem(sys.modules, "vggt", None)  # as if not installed, even where it is
    with pytest.raises(EncoderUnavailableError, match=install) as err:
        build_encoder(get_spec(name).config("tiny"))
    assert isinstance(err.value, ImportError) and "\n" not in str(err.value)  # one line for the CLI
    row = describe(get_spec(name))  # the registry table still lists it
    assert "unavailable" not in row and row["requires"] and row["maps_paper_scale"]["A23"] == 2048


def test_the_wrong_fork_is_named(monkeypatch):
    _install(monkeypatch, FakeFastAggregator)
    with pytest.raises(EncoderUnavailableError, match="installed `vggt` module is FastVGGT's.*one at a time"):
        build_encoder(get_spec("vggt").config("tiny"))
    _install(monkeypatch, FakeAggregator)
    with pytest.raises(EncoderUnavailableError, match="installed `vggt` module is VGGT's"):
        build_encoder(get_spec("fastvggt").config("tiny"))


def test_maps_are_the_patch_tokens_of_each_layer_with_prefix_tokens_dropped(fake_vggt):
    encoder = _tiny()
    assert encoder.input_size == 64 and encoder.grid_size == 8
    assert encoder.maps == ("A4", "A11", "A17", "A23") and encoder.native_map == "A23"
    assert encoder.map_channels() == {f"A{k}": 64 for k in range(24)}  # frame + global: 2 x 32
    x = encoder.encode_inputs(_images(size=48))  # resized; not normalised (the aggregator does that)
    assert x.shape == (4, 3, 64, 64) and 0 <= float(x.min()) and float(x.max()) <= 1
    out = encoder.forward_inputs(x, maps=("A0", "A23")).maps
    assert encoder.aggregator.seen[-1].shape == (4, 1, 3, 64, 64)  # each image its own sequence
    tokens, start = encoder.aggregator(x[:, None])
    assert start == 5
    for k in (0, 23):
        grid = tokens[k][:, 0, 5:].reshape(4, 8, 8, 64).permute(0, 3, 1, 2)  # (N, 2C, 8, 8)
        assert torch.equal(out[f"A{k}"], grid)
    again = encoder.forward_inputs(x, maps=("A0", "A23")).maps
    assert all(torch.equal(out[k], again[k]) for k in out)  # bitwise deterministic
    assert encoder.freeze().maps_cacheable and not encoder.stochastic


def test_sequences_group_consecutive_images(fake_vggt):
    single, grouped = _tiny(), _tiny(sequence_length=2)
    x = single.encode_inputs(_images())
    a = single.forward_inputs(x, maps=("A23",)).maps["A23"]
    b = grouped.forward_inputs(x, maps=("A23",)).maps["A23"]
    assert grouped.aggregator.seen[-1].shape == (2, 2, 3, 64, 64)  # (B, S) = (N / 2, 2)
    tokens, start = grouped.aggregator(x.view(2, 2, 3, 64, 64))
    torch.testing.assert_close(b, tokens[23][:, :, start:].reshape(4, 8, 8, 64).permute(0, 3, 1, 2))
    assert not torch.allclose(a, b)  # the global blocks saw the other view
    assert not grouped.freeze().maps_cacheable  # a map depends on its neighbour
    with pytest.raises(ValueError, match="3 images do not split into sequences of sequence_length=2"):
        grouped.forward_inputs(x[:3])


def test_export_round_trips_and_vggt_checkpoints_load(fake_vggt, tmp_path):
    encoder = _tiny()
    x = encoder.encode_inputs(_images())
    maps = encoder.forward_inputs(x).maps
    encoder.save_pretrained(tmp_path / "export")
    assert json.loads((tmp_path / "export" / "aggregator_config.json").read_text())["depth"] == 24
    again = load_encoder(tmp_path / "export")
    assert all(torch.equal(m, again.forward_inputs(x).maps[k]) for k, m in maps.items())

    # VGGT's own layout (config.json of VGGT.__init__ + the whole model's weights, heads included)
    state = {f"aggregator.{k}": v for k, v in encoder.aggregator.state_dict().items()}
    (tmp_path / "hub").mkdir()
    (tmp_path / "hub" / "config.json").write_text(
        json.dumps({"img_size": 64, "patch_size": 8, "embed_dim": 32})
    )
    save_file({**state, "camera_head.weight": torch.zeros(1)}, str(tmp_path / "hub" / "model.safetensors"))
    config = VGGTConfig(name="vggt", source=str(tmp_path / "hub"), input_size=64)
    loaded = build_encoder(config)
    assert all(torch.equal(m, loaded.forward_inputs(x).maps[k]) for k, m in maps.items())
    (tmp_path / "pt").mkdir()  # FastVGGT's README: a .pt (facebook/VGGT_tracker_fixed) + VGGT's config.json
    torch.save(state, tmp_path / "pt" / "model_tracker_fixed_e20.pt")
    (tmp_path / "pt" / "config.json").write_text((tmp_path / "hub" / "config.json").read_text())
    from_pt = build_encoder(config.replace(source=str(tmp_path / "pt")))
    assert all(torch.equal(m, from_pt.forward_inputs(x).maps[k]) for k, m in maps.items())
    with pytest.raises(ValueError, match="do not fit.*'embed_dim': 1024"):  # a bare file: VGGT-1B's shapes
        build_encoder(config.replace(source=str(tmp_path / "pt" / "model_tracker_fixed_e20.pt")))


def test_checkpoint_errors(fake_vggt, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="has no weights"):
        build_encoder(VGGTConfig(source=str(tmp_path / "empty")))
    save_file({"camera_head.weight": torch.zeros(1)}, str(tmp_path / "heads.safetensors"))
    with pytest.raises(ValueError, match="no aggregator"):
        build_encoder(VGGTConfig(source=str(tmp_path / "heads.safetensors")))
    start = time.monotonic()
    with pytest.raises(WeightsUnavailableError, match="HF_HUB_OFFLINE=1"):
        build_encoder(get_spec("vggt").config("paper"))  # facebook/VGGT-1B, not cached
    assert time.monotonic() - start < 5
    with pytest.raises(ValueError, match="sequence_length=0"):
        VGGTConfig(sequence_length=0)
    with pytest.raises(ValueError, match="aggregator layers A<k>"):
        VGGTConfig(maps=("L2",))
    with pytest.raises(ValueError, match="multiple of the patch size 8"):
        _tiny(input_size=60)


def test_fastvggt_exposes_its_dpt_layers(fake_fastvggt):
    encoder = _tiny("fastvggt", merging=2, sequence_length=2)
    assert encoder.aggregator.merging == 2 and encoder.aggregator.attn.patch_width == 8
    assert encoder.aggregator.camera_token.dtype == torch.bfloat16  # FastVGGT computes in bf16
    assert encoder.map_channels() == {f"A{k}": 64 for k in DPT_LAYERS}
    x = encoder.encode_inputs(_images())
    out = encoder.forward_inputs(x).maps
    tokens, start = encoder.aggregator(x.view(2, 2, 3, 64, 64))
    assert list(out) == ["A4", "A11", "A17", "A23"] and out["A11"].dtype == torch.float32
    expected = tokens[1][:, :, start:].reshape(4, 8, 8, 64).permute(0, 3, 1, 2)
    assert torch.equal(out["A11"], expected.float())
    with pytest.raises(ValueError, match="merging=0 needs sequences of >= 2 images"):
        VGGTConfig(name="fastvggt", merging=0)
    with pytest.raises(ValueError, match="FastVGGT's option"):
        VGGTConfig(name="vggt", merging=0)
    with pytest.raises(ValueError, match="A5"):
        encoder.forward_inputs(x, maps=("A5",))


def test_vggt_drives_the_policy(fake_vggt):
    from robot_dift.constants import OBS_IMAGES, TASK
    from robot_dift.policy.policy import RobotDiftPolicy
    from robot_dift.presets import resolve_encoder, resolve_policy

    torch.manual_seed(0)
    config = resolve_policy("tiny", resolve_encoder("tiny", "vggt"), freeze_encoder=True)
    policy = RobotDiftPolicy(config).eval()
    obs = {OBS_IMAGES: torch.randint(0, 256, (1, 2, 2, 3, 64, 64), dtype=torch.uint8), TASK: ["push"]}
    actions = policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))
    assert config.fpn.maps == ("A4", "A11", "A17", "A23") and actions.shape == (1, 8, 4)
    assert torch.isfinite(actions).all()
