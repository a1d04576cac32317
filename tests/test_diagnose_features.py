"""Feature sources of the diagnostics: reference sources, the backbone / policy adapters, the readout attention."""

import numpy as np
import pytest
import torch

from robot_dift.diagnose.features import (
    FUSED,
    BackboneSource,
    PixelSource,
    PolicySource,
    RandomSource,
    load_source,
    readout_attention,
    source_name,
)


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(0).integers(0, 256, size=(3, 48, 48, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def policy():
    from robot_dift.policy.policy import PolicyConfig, RobotDiftPolicy

    torch.manual_seed(0)
    return RobotDiftPolicy(PolicyConfig(preset="tiny")).eval()


def test_pixel_source_maps(images):
    out = PixelSource()(images, ["a"] * 3)
    assert set(out) == {"rgb", "rgb_s8", "patch5"}
    assert out["rgb"].shape == (3, 3, 48, 48) and out["rgb_s8"].shape == (3, 3, 6, 6)
    assert out["patch5"].shape == (3, 75, 48, 48)
    assert torch.allclose(out["rgb"].mean(dim=(2, 3)), torch.zeros(3, 3), atol=1e-6)  # mean colour removed
    # unfold orders channels as (colour, tap): the centre tap (12 of 25) of each colour is the pixel itself
    assert torch.allclose(out["patch5"][:, [12, 37, 62]], out["rgb"], atol=1e-6)
    assert PixelSource().primary == "patch5"


def test_random_source_is_fixed_by_its_seed_and_leaves_the_global_rng_alone(images):
    state = torch.random.get_rng_state()
    a, b, c = RandomSource(seed=0), RandomSource(seed=0), RandomSource(seed=1)
    assert torch.equal(torch.random.get_rng_state(), state)
    fa, fb, fc = a(images, ["x"] * 3), b(images, ["y"] * 3), c(images, ["x"] * 3)
    assert set(fa) == {"c1", "c2", "c3", FUSED} and fa["c3"].shape == (3, 64, 6, 6)
    assert all(torch.equal(fa[k], fb[k]) for k in fa)  # text-blind and seed-determined
    assert not torch.equal(fa["c1"], fc["c1"])


def test_backbone_source_with_s2fpn(images):
    from robot_dift.backbone.robot_dift import RobotDiftBackbone

    from robot_dift.presets import get_preset, resolve_sd_source
    from robot_dift.readout.s2fpn import S2FPN, FPNConfig

    backbone = RobotDiftBackbone.from_source(resolve_sd_source(get_preset("tiny")))
    fpn = S2FPN(FPNConfig(width=32, groups=8), backbone.map_channels())
    src = BackboneSource(backbone, fpn, "tiny", input_size=64, maps=("mid", "us10"))
    assert src.maps == ("mid", "us10", "us3", "us6", "us8") and src.primary == FUSED
    out = src(images, ["push the button"] * 3)
    assert out[FUSED].shape == (3, 32, 8, 8) and out["us10"].shape[-1] == 16
    again = src(images, ["push the button"] * 3)
    assert torch.equal(out[FUSED], again[FUSED])  # deterministic


def test_readout_attention_reproduces_the_modules_cross_attention(policy, images):
    src = PolicySource(policy, "tiny-policy")
    texts = ["push the button", "open the drawer", ""]
    fused = src(images, texts)[FUSED]
    text = policy.readout_text(texts)
    with torch.no_grad():
        probs, out = readout_attention(policy.readout, fused, text)
        reference = policy.readout.per_view_tokens(fused[:, None], text)[:, 0] - policy.readout.text_adapter(
            text
        )
    assert torch.allclose(out, reference, atol=1e-5)
    assert torch.allclose(probs.sum(-1), torch.ones_like(probs.sum(-1)), atol=1e-5)
    att = src.attention(images, texts)
    assert att.shape == (3, *fused.shape[-2:]) and torch.allclose(
        att.flatten(1).sum(1), torch.ones(3), atol=1e-5
    )


def test_policy_source_actions_are_seeded(policy, images):
    src = PolicySource(policy, "tiny-policy")
    assert src.action_cameras == ("corner", "gripperPOV") and src.has_attention
    views = {"corner": images, "gripperPOV": images[::-1].copy()}
    a = src.actions(views, ["x"] * 3, seed=3)
    assert a.shape == (3, policy.horizon, policy.action_dim)
    assert torch.equal(a, src.actions(views, ["x"] * 3, seed=3))
    with pytest.raises(ValueError, match="missing \\['gripperPOV'\\]"):
        src.actions({"corner": images}, ["x"] * 3)


def test_reference_sources_declare_what_they_lack(images):
    src = PixelSource()
    assert not src.has_attention and src.action_cameras == ()
    with pytest.raises(NotImplementedError, match="no language-readout attention"):
        src.attention(images, ["x"] * 3)
    with pytest.raises(ValueError, match="uint8 numpy array"):
        src(images.astype(np.float32), ["x"] * 3)
    with pytest.raises(ValueError, match="one instruction per image"):
        src(images, ["x"])


def test_load_source_specs(tmp_path, policy):
    assert isinstance(load_source("pixels"), PixelSource)
    assert load_source("random:5").seed == 5 and load_source("random:5").name == "random:5"
    assert source_name("policy:/runs/a/policy/") == "policy:policy"
    policy.save_pretrained(tmp_path / "pol")
    loaded = load_source(f"policy:{tmp_path / 'pol'}")
    assert isinstance(loaded, PolicySource) and loaded.name == "policy:pol"
    with pytest.raises(ValueError, match="unknown feature source 'dino'"):
        load_source("dino")
    with pytest.raises(FileNotFoundError, match="not a saved Robot-DIFT policy"):
        load_source(f"policy:{tmp_path}")
