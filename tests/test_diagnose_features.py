"""Feature sources of the diagnostics: reference sources, the encoder / export / policy adapters, keyed
encoder noise, spec parsing, and the readout attention."""

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import tiny_policy

from robot_dift.diagnose.features import (
    FUSED,
    EncoderSource,
    PixelSource,
    PolicySource,
    RandomSource,
    load_source,
    load_sources,
    readout_attention,
    source_name,
    source_names,
    split_label,
)


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(0).integers(0, 256, size=(3, 48, 48, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return tiny_policy().eval()


@pytest.fixture(scope="module")
def exports(tmp_path_factory, policy):
    """Tiny stand-ins of the comparison grid's backbones (folders), built once."""
    root = tmp_path_factory.mktemp("exports")
    torch.manual_seed(1)
    out = {
        "stage1": policy.save_encoder_export(root / "robot_dift_stage1"),
        "dino": tiny_policy("dinov2").encoder.save_pretrained(root / "dino"),
        "robot_dino": tiny_policy("robot-dino").save_encoder_export(root / "robot_dino_stage1"),
        "resnet_policy": tiny_policy("resnet18-gn", "native").save_pretrained(root / "resnet_policy"),
    }
    return out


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


def test_stage1_export_source_is_the_encoder_and_its_s2fpn(exports, policy, images):
    src = load_source(f"backbone:{exports['stage1']}")
    assert isinstance(src, EncoderSource) and src.name == "backbone:robot_dift_stage1"
    assert src.maps == ("us3", "us6", "us8") and src.primary == FUSED and not src.stochastic
    texts = ["push the button"] * 3
    out = src(images, texts)
    # the same numbers as the policy's own encoder + S2-FPN on its own image path
    from robot_dift.policy.policy import preprocess_images

    x = preprocess_images(torch.from_numpy(images).permute(0, 3, 1, 2), policy.encoder.input_size)
    with torch.no_grad():
        ref = policy.encoder(x, texts, ("us3", "us6", "us8"))
        fused = policy.fpn(ref)
    assert torch.allclose(out[FUSED], fused, atol=1e-5) and out[FUSED].shape == (3, 32, 8, 8)
    assert torch.equal(out[FUSED], src(images, texts)[FUSED])  # deterministic
    d = src.describe()
    assert d["encoder"] == "robot-dift" and d["fpn"]["maps"] == ["us3", "us6", "us8"] and "noise" not in d


def test_vit_exports_with_and_without_s2fpn(exports, images):
    dino = load_source(f"backbone:{exports['dino']}")
    assert not dino.has_fused and dino.primary == "L11" and dino.maps == ("L2", "L5", "L8", "L11")
    out = dino(images, ["x"] * 3)
    assert out["L11"].shape == (3, 32, 8, 8) and FUSED not in out
    rd = load_source(f"backbone:{exports['robot_dino']}")
    assert rd.has_fused and rd.describe()["encoder"] == "robot-dino"
    assert rd(images, ["x"] * 3)[FUSED].shape[1] == 32


def test_backbone_spec_errors_name_the_fix(exports, tmp_path):
    with pytest.raises(ValueError, match="is a saved policy: use policy:"):
        load_source(f"backbone:{exports['resnet_policy']}")
    with pytest.raises(FileNotFoundError, match="not an encoder export"):
        load_source(f"backbone:{tmp_path}")
    import shutil

    broken = shutil.copytree(exports["stage1"], tmp_path / "broken")
    (broken / "fpn.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="records an S2-FPN but fpn.safetensors is missing"):
        load_source(f"backbone:{broken}")


def test_raw_dift_noise_is_keyed_by_seed_and_image_position(tiny_folder, images):
    src = load_source(f"encoder:dift@{tiny_folder}")
    assert src.stochastic and src.name == f"encoder:dift@{Path(tiny_folder).name}" and not src.has_fused
    assert src.primary == "us6"  # DIFT's own map
    texts = ["x"] * 3
    a = src(images, texts)["us6"]
    assert torch.equal(a, src(images, texts)["us6"])  # reseeded per call: reproducible
    src.batch_size = 1
    assert torch.allclose(a, src(images, texts)["us6"], atol=1e-5)  # independent of batching
    b = src(images[[0, 0]], ["x"] * 2)["us6"]
    assert not torch.allclose(b[0], b[1], atol=1e-4)  # per-image: the same frame, two positions, two draws
    src.set_noise(0, "shared")
    b = src(images[[0, 0]], ["x"] * 2)["us6"]
    assert torch.equal(b[0], b[1])
    src.set_noise(1, "per-image")
    assert not torch.allclose(a, src(images, texts)["us6"], atol=1e-4)
    assert src.describe()["noise"]["seed"] == 1
    clean = load_source(f"encoder:dift-clean@{tiny_folder}")
    assert not clean.stochastic and "noise" not in clean.describe()
    assert torch.equal(clean(images, texts)["us6"], clean(images, texts)["us6"])
    with pytest.raises(ValueError, match="encoder noise 'bad'"):
        src.set_noise(0, "bad")


def test_registry_encoders_at_the_tiny_preset(images, tiny_folder):
    dift = load_source("encoder:dift")  # the tiny random SD folder
    assert dift.stochastic and dift.describe()["input_size"] == 64
    resnet = load_source("encoder:resnet18-gn")
    assert resnet.primary == "res4" and resnet(images, ["x"] * 3)["res4"].ndim == 4
    n2 = load_source(f"encoder:dift@{tiny_folder}#ensemble_size=2;timestep=100")  # like the grid's dift-n8
    assert n2.encoder.config.ensemble_size == 2 and n2.encoder.config.timestep == 100
    assert n2.name == f"encoder:dift@{Path(tiny_folder).name}#ensemble_size=2;timestep=100"
    assert n2(images[:1], ["x"])["us6"].shape == (1, 64, 8, 8)
    with pytest.raises(ValueError, match="write KEY=VALUE"):
        load_source("encoder:dift#ensemble_size")
    with pytest.raises(ValueError, match="bad field in \\['ensemble'\\].*fields: source"):
        load_source("encoder:dift#ensemble=2")
    with pytest.raises(KeyError, match="unknown encoder .dinov22."):
        load_source("encoder:dinov22")


def test_resnet_native_policy_reads_one_map_and_has_no_attention(exports, images):
    src = load_source(f"policy:{exports['resnet_policy']}")
    assert isinstance(src, PolicySource) and not src.has_fused and src.primary == "res4"
    assert not src.has_attention and src.action_cameras == ("corner", "gripperPOV")
    assert set(src(images, ["x"] * 3)) == {"res4"}
    with pytest.raises(NotImplementedError, match="no language-readout attention"):
        src.attention(images, ["x"] * 3)
    views = {"corner": images, "gripperPOV": images}
    a = src.actions(views, ["x"] * 3, seed=2)
    assert torch.equal(a, src.actions(views, ["x"] * 3, seed=2)) and a.shape[0] == 3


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
    assert not src.has_attention and src.action_cameras == () and not src.stochastic
    src.set_noise(3, "shared")  # a no-op for deterministic sources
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
    assert source_name("encoder:dift@/x/teacher") == "encoder:dift@teacher"
    assert split_label("Robot-DIFT=backbone:/a=b/c") == ("Robot-DIFT", "backbone:/a=b/c")
    assert split_label("backbone:/a=b/c") == (None, "backbone:/a=b/c")
    assert source_name("rd=backbone:/x/y") == "rd"
    assert source_names(["backbone:/r/a/backbone_ema", "backbone:/r/b/backbone_ema", "pixels"]) == [
        "backbone:a/backbone_ema",
        "backbone:b/backbone_ema",
        "pixels",
    ]
    with pytest.raises(ValueError, match="feature sources repeat"):
        source_names(["pixels", "pixels"])
    policy.save_pretrained(tmp_path / "pol")
    loaded = load_sources([f"mine=policy:{tmp_path / 'pol'}", "random"])
    assert isinstance(loaded[0], PolicySource) and [s.name for s in loaded] == ["mine", "random"]
    with pytest.raises(ValueError, match="unknown feature source 'dino'"):
        load_source("dino")
    with pytest.raises(FileNotFoundError, match="not a saved policy"):
        load_source(f"policy:{tmp_path}")


def test_diagnose_uses_only_the_encoder_registry():
    import robot_dift.diagnose as pkg

    for file in Path(pkg.__file__).parent.glob("*.py"):
        text = file.read_text()
        for old in ("robot_dift.backbone.robot_dift", "RobotDiftBackbone", "FeatureBackbone", ".backbone,"):
            assert old not in text, (file.name, old)
