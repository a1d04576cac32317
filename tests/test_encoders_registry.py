"""Every registry entry at its tiny configuration: it builds, its maps are what `map_channels()` declares,
ordered coarse to fine as S2-FPN needs, deterministic where it should be, frozen by `freeze()`, and its
export folder rebuilds the same encoder."""

import importlib.util
import sys

import pytest
import torch

from robot_dift.encoders import ENCODERS, EncoderConfig, build_encoder, get_spec, load_encoder
from robot_dift.encoders.registry import describe
from robot_dift.encoders.vggt import EncoderUnavailableError
from robot_dift.readout.s2fpn import S2FPN, FPNConfig

NAMES = list(ENCODERS)
NEEDS_PACKAGE = [n for n in NAMES if ENCODERS[n].requires]


def _names():
    return list(NAMES)


def _config(name, tiny_folder, monkeypatch=None):
    """The tiny config (+ the tiny SD folder as source). VGGT / FastVGGT cannot be installed here: where
    the package is missing they run on test_encoders_vggt.py's stand-in aggregators (the adapter's own
    code path)."""
    spec = get_spec(name)
    if spec.requires and monkeypatch is not None and importlib.util.find_spec("vggt") is None:
        from test_encoders_vggt import FakeAggregator, FakeFastAggregator, _install

        _install(monkeypatch, FakeFastAggregator if name == "fastvggt" else FakeAggregator)
    return spec.config("tiny", **({"source": str(tiny_folder)} if spec.needs_sd_source else {}))


def _images(n=2, size=64, seed=0):
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed))


def _run(encoder, maps=None, seed=0):
    x = encoder.encode_inputs(_images())
    shape = encoder.noise_shape(x) if encoder.stochastic else None
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(seed)) if shape else None
    return encoder.forward_inputs(x, ["push the button", "open the drawer"], maps, noise).maps


@pytest.mark.parametrize("name", NAMES)
def test_builds_at_tiny_scale_with_the_maps_it_declares(name, tiny_folder, monkeypatch):
    torch.manual_seed(0)
    encoder = build_encoder(_config(name, tiny_folder, monkeypatch))
    channels = encoder.map_channels()
    assert encoder.maps and set(encoder.maps) <= set(channels) and encoder.native_map in channels
    out = _run(encoder)
    assert list(out) == list(encoder.maps)
    for m, t in out.items():
        assert t.ndim == 4 and t.shape[:2] == (2, channels[m]) and torch.isfinite(t).all(), (m, t.shape)
    native = _run(encoder, (encoder.native_map,))[encoder.native_map]
    assert native.shape[1] == channels[encoder.native_map]


@pytest.mark.parametrize("name", _names())
def test_maps_are_listed_coarse_to_fine_and_feed_the_s2fpn(name, tiny_folder, monkeypatch):
    encoder = build_encoder(_config(name, tiny_folder, monkeypatch))
    out = _run(encoder, tuple(encoder.map_channels()))  # every map, in the declared order
    sizes = [tuple(t.shape[-2:]) for t in out.values()]
    assert all(b[0] >= a[0] and b[1] >= a[1] for a, b in zip(sizes, sizes[1:], strict=False)), dict(
        zip(out, sizes, strict=True)
    )
    spec = get_spec(name)
    read = encoder.config.maps or spec.default_maps  # what resolve_policy gives S2-FPN at this scale
    fpn = S2FPN(FPNConfig(maps=read, width=32, groups=8), encoder.map_channels())
    with torch.no_grad():
        fused = fpn(_run(encoder, read))
    assert fused.shape[:2] == (2, 32)


@pytest.mark.parametrize("name", NAMES)
def test_deterministic_encoders_are_bitwise_deterministic(name, tiny_folder, monkeypatch):
    encoder = build_encoder(_config(name, tiny_folder, monkeypatch)).freeze()
    a, b = _run(encoder), _run(encoder)  # stochastic ones: the same noise
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert encoder.maps_cacheable  # frozen: deterministic maps, or a stochastic one's fixed noise draws
    assert encoder.stochastic == (name in ("dift", "sit"))
    if encoder.stochastic:
        c = _run(encoder, seed=1)
        assert not all(torch.equal(a[k], c[k]) for k in a)


@pytest.mark.parametrize("name", NAMES)
def test_freeze_is_frozen_by_construction(name, tiny_folder, monkeypatch):
    encoder = build_encoder(_config(name, tiny_folder, monkeypatch)).freeze()
    assert not any(p.requires_grad for p in encoder.parameters())
    encoder.train()
    assert not encoder.training and all(not m.training for m in encoder.modules())


@pytest.mark.parametrize("name", NAMES)
def test_export_folder_rebuilds_the_same_encoder(name, tiny_folder, monkeypatch, tmp_path):
    torch.manual_seed(0)
    encoder = build_encoder(_config(name, tiny_folder, monkeypatch))
    maps = _run(encoder)
    encoder.save_pretrained(tmp_path / name)
    again = load_encoder(tmp_path / name)
    assert type(again) is type(encoder) and again.config.replace(source=None) == encoder.config.replace(
        source=None
    )
    out = _run(again)
    assert all(torch.equal(maps[k], out[k]) for k in maps), name


@pytest.mark.parametrize("name", NAMES)
def test_configs_round_trip_and_describe(name, tiny_folder):
    spec = get_spec(name)
    for scale in ("tiny", "paper"):
        config = spec.config(scale)
        assert EncoderConfig.from_dict(config.to_dict()) == config
    row = describe(spec)
    assert "unavailable" not in row, row
    assert set(spec.default_maps) <= set(row["maps_paper_scale"]), (
        spec.default_maps,
        row["maps_paper_scale"],
    )
    assert row["family"] and row["readouts"] == ["s2fpn", "concat", "single", "native"]


@pytest.mark.parametrize("name", NEEDS_PACKAGE)
def test_entries_that_need_a_package_say_so(name, tiny_folder, monkeypatch):
    monkeypatch.setitem(sys.modules, "vggt", None)
    with pytest.raises(EncoderUnavailableError, match="Install it"):
        build_encoder(_config(name, tiny_folder))


def test_lookup_errors_suggest_a_name():
    with pytest.raises(KeyError, match="did you mean 'fastvggt'"):
        get_spec("fast-vggt")
    with pytest.raises(ValueError, match="unknown encoder 'sitt' \\(did you mean 'sit'\\?\\)"):
        EncoderConfig.from_dict({"name": "sitt"})


@pytest.mark.parametrize("name", _names())
def test_bf16_weights_take_fp32_images(name, tiny_folder, monkeypatch):
    """The deployed bf16 path (`bench latency --dtype bf16`, eval/serve `--dtype bf16`) hands every encoder
    float [0, 1] frames: each must bring them to its weights' dtype itself."""
    from robot_dift.policy.inference import cast_module

    torch.manual_seed(0)
    encoder = cast_module(build_encoder(_config(name, tiny_folder, monkeypatch)).freeze(), torch.bfloat16)
    with torch.inference_mode():
        out = encoder(_images(), ["push the button", "open the drawer"])
    assert out and all(t.is_floating_point() and torch.isfinite(t.float()).all() for t in out.values())
