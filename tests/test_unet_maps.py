import pytest
import torch
from diffusers import UNet2DConditionModel

from robot_dift.backbone.sd import SD21_UNET_CONFIG
from robot_dift.backbone.unet_maps import UNetFeatureExtractor, unet_tap_modules
from robot_dift.constants import UNET_MAP_NAMES


def _inputs(unet, n=2, size=16):
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(n, 4, size, size, generator=g),
        torch.tensor([261.0] * n),
        torch.randn(n, 77, unet.config.cross_attention_dim, generator=g),
    )


def _reference_maps(unet, sample, t, text):
    """Independent forward hooks on the plain diffusers model, at the docs/facts.md section 1 modules."""
    ub = unet.up_blocks
    modules = {
        "mid": unet.mid_block,
        "us1": ub[0].resnets[0],
        "us2": ub[0].resnets[1],
        "us3": ub[0].upsamplers[0],
        "us4": ub[1].attentions[0],
        "us5": ub[1].attentions[1],
        "us6": ub[1].upsamplers[0],
        "us7": ub[2].attentions[0],
        "us8": ub[2].attentions[1],
        "us9": ub[2].upsamplers[0],
        "us10": ub[3].attentions[0],
    }
    out, handles = {}, []
    for name, m in modules.items():
        handles.append(
            m.register_forward_hook(
                lambda _m, _i, o, name=name: out.__setitem__(name, o[0] if isinstance(o, tuple) else o)
            )
        )
    with torch.no_grad():
        unet(sample, t, encoder_hidden_states=text)
    for h in handles:
        h.remove()
    return out


def test_numbering_matches_hooks_on_plain_diffusers_model(tiny_components):
    unet = tiny_components.unet
    fx = UNetFeatureExtractor(unet, early_stop=False)
    assert fx.available_maps == UNET_MAP_NAMES
    sample, t, text = _inputs(unet)
    ref = _reference_maps(unet, sample, t, text)
    with torch.no_grad():
        got = fx(sample, t, text, UNET_MAP_NAMES)
    assert list(got) == list(UNET_MAP_NAMES)
    for name in UNET_MAP_NAMES:
        assert torch.equal(got[name], ref[name]), name
    # us3 / us6 / us9 are the upsampler outputs (resolution doubles there)
    assert got["us3"].shape[-1] == 2 * got["us2"].shape[-1]
    assert got["us6"].shape[-1] == 2 * got["us5"].shape[-1]
    assert got["us9"].shape[-1] == 2 * got["us8"].shape[-1]
    assert {k: v.shape[1] for k, v in got.items()} == fx.map_channels()


@pytest.mark.parametrize("maps", [("us3",), ("us3", "us6", "us8"), ("mid", "us10"), ("us8", "us1")])
def test_early_stop_equals_full_forward(tiny_components, maps):
    unet = tiny_components.unet
    sample, t, text = _inputs(unet)
    with torch.no_grad():
        full = UNetFeatureExtractor(unet, early_stop=False)(sample, t, text, maps)
        early = UNetFeatureExtractor(unet, early_stop=True)(sample, t, text, maps)
    assert list(early) == list(maps)
    for name in maps:
        assert torch.equal(full[name], early[name])


def test_early_stop_skips_the_rest_of_the_decoder(tiny_components):
    unet = tiny_components.unet
    calls = []
    h = unet.up_blocks[3].register_forward_hook(lambda *_: calls.append("up3"))
    h2 = unet.conv_out.register_forward_hook(lambda *_: calls.append("conv_out"))
    try:
        with torch.no_grad():
            UNetFeatureExtractor(unet)(*_inputs(unet), ("us3", "us6", "us8"))
        assert calls == []
        with torch.no_grad():
            UNetFeatureExtractor(unet, early_stop=False)(*_inputs(unet), ("us8",))
        assert calls == ["up3", "conv_out"]
    finally:
        h.remove()
        h2.remove()
    # hooks are removed after each call
    assert all(not m._forward_hooks for m in unet_tap_modules(unet).values())


def test_sd21_shapes_on_meta_device():
    """The SD2.1 architecture (no weights needed on the meta device) gives the table of docs/facts.md section 1 at 256 px."""
    with torch.device("meta"):
        unet = UNet2DConditionModel(**SD21_UNET_CONFIG)
        got = UNetFeatureExtractor(unet)(
            torch.randn(1, 4, 32, 32), torch.tensor([261.0]), torch.randn(1, 77, 1024), UNET_MAP_NAMES
        )
    expected = {
        "mid": (1280, 4, 4),
        "us1": (1280, 4, 4),
        "us2": (1280, 4, 4),
        "us3": (1280, 8, 8),
        "us4": (1280, 8, 8),
        "us5": (1280, 8, 8),
        "us6": (1280, 16, 16),
        "us7": (640, 16, 16),
        "us8": (640, 16, 16),
        "us9": (640, 32, 32),
        "us10": (320, 32, 32),
    }
    assert {k: tuple(v.shape[1:]) for k, v in got.items()} == expected


def test_bad_map_names(tiny_components):
    fx = UNetFeatureExtractor(tiny_components.unet)
    with pytest.raises(ValueError, match="us11"):
        fx(*_inputs(tiny_components.unet), ("us11",))
    with pytest.raises(ValueError, match="duplicate"):
        fx(*_inputs(tiny_components.unet), ("us3", "us3"))
