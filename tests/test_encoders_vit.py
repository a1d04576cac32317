"""The ViT encoders (DINOv2, DINOv3, CLIP, SigLIP / SigLIP 2, Robot-DINO): which hidden state each map is,
the processors' normalisation, local-folder loading and its errors."""

import json
import time

import pytest
import torch
from transformers.image_utils import IMAGENET_DEFAULT_STD, OPENAI_CLIP_MEAN

from robot_dift.encoders import build_encoder, get_spec, load_encoder
from robot_dift.encoders.vit import ViTConfig
from robot_dift.hub import WeightsUnavailableError


def _images(n=2, size=64, seed=0):
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed))


def _vit(name, **fields):
    torch.manual_seed(0)
    return build_encoder(get_spec(name).config("tiny", **fields))


def _grid(tokens, prefix, g=8):
    return tokens[:, prefix:].transpose(1, 2).reshape(tokens.shape[0], -1, g, g)  # (N, C, g, g)


@pytest.mark.parametrize("name", ["dinov2", "robot-dino"])
def test_dinov2_layers_are_layernormed_block_outputs(name):
    encoder = _vit(name)
    assert encoder.maps == ("L2", "L5", "L8", "L11") and encoder.native_map == "L11" and encoder.prefix == 1
    x = encoder.encode_inputs(_images())
    maps = encoder.forward_inputs(x, maps=("L0", "L5", "L11")).maps
    with torch.no_grad():
        ref = encoder.model(pixel_values=x, output_hidden_states=True)
    torch.testing.assert_close(maps["L11"], _grid(ref.last_hidden_state, 1))  # the model's own output
    for i in (0, 5):
        torch.testing.assert_close(maps[f"L{i}"], _grid(encoder.model.layernorm(ref.hidden_states[i + 1]), 1))
    if name == "dinov2":
        assert encoder.make_distiller(None) is None  # no Teacher; robot-dino's Stage I: test_distill


def test_dinov3_drops_the_cls_and_register_tokens():
    encoder = _vit("dinov3")
    assert encoder.model.config.num_register_tokens == 2 and encoder.prefix == 3  # CLS + 2 registers
    x = encoder.encode_inputs(_images())
    maps = encoder.forward_inputs(x, maps=("L3", "L11")).maps
    with torch.no_grad():
        ref = encoder.model(pixel_values=x, output_hidden_states=True)
    assert ref.last_hidden_state.shape[1] == 3 + 64
    torch.testing.assert_close(maps["L11"], ref.last_hidden_state[:, 3:].transpose(1, 2).reshape(2, 32, 8, 8))
    torch.testing.assert_close(maps["L3"], _grid(encoder.model.norm(ref.hidden_states[4]), 3))


def test_clip_last_is_the_unnormed_last_hidden_state_without_cls():
    encoder = _vit("clip")
    assert encoder.maps == ("last",) and encoder.native_map == "last"
    x = encoder.encode_inputs(_images())
    maps = encoder.forward_inputs(x, maps=("L0", "L1", "last")).maps
    with torch.no_grad():
        ref = encoder.model(pixel_values=x, output_hidden_states=True)
    torch.testing.assert_close(maps["last"], _grid(ref.last_hidden_state, 1))
    torch.testing.assert_close(maps["last"], maps["L1"])  # post-LayerNorm only feeds the pooled CLS
    torch.testing.assert_close(maps["L0"], _grid(ref.hidden_states[1], 1))


@pytest.mark.parametrize("name", ["siglip", "siglip2"])
def test_siglip_last_is_post_layernormed_with_no_pooling_head(name):
    encoder = _vit(name)
    assert encoder.prefix == 0 and not encoder.model.config.vision_use_head
    assert not any("head" in n.split(".")[0] for n, _ in encoder.model.named_children())
    x = encoder.encode_inputs(_images())
    maps = encoder.forward_inputs(x, maps=("L1", "last")).maps
    with torch.no_grad():
        ref = encoder.model(pixel_values=x, output_hidden_states=True)
    torch.testing.assert_close(maps["last"], _grid(ref.last_hidden_state, 0))
    torch.testing.assert_close(maps["last"], _grid(encoder.model.post_layernorm(ref.hidden_states[2]), 0))
    torch.testing.assert_close(maps["L1"], _grid(ref.hidden_states[2], 0))


def test_normalisation_follows_the_processors_conventions():
    clip = _vit("clip")
    assert clip.model.config._attn_implementation == "sdpa"
    assert clip.mean.flatten()[0] == pytest.approx(OPENAI_CLIP_MEAN[0])  # 0.48145466
    assert _vit("dinov2").std.flatten()[2] == pytest.approx(IMAGENET_DEFAULT_STD[2])  # 0.225
    assert _vit("dinov3").std.flatten()[2] == pytest.approx(0.225)
    siglip = _vit("siglip")
    px = siglip.encode_inputs(torch.ones(1, 3, 64, 64))
    assert torch.equal(px, torch.ones_like(px))  # (1 - 0.5) / 0.5
    own = _vit("dinov2", mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))
    x = _images(1)
    assert torch.equal(own.encode_inputs(x), x)  # a config's mean/std win
    resized = _vit("clip").encode_inputs(_images(1, size=48))  # resized to input_size, antialiased
    assert resized.shape == (1, 3, 64, 64)


def test_local_folder_loading_round_trips_and_reads_the_processor(tmp_path):
    clip = _vit("clip")
    x = _images()
    maps = clip(x)
    clip.save_pretrained(tmp_path / "export")
    again = load_encoder(tmp_path / "export")
    assert torch.equal(again(x)["last"], maps["last"])

    clip.model.save_pretrained(tmp_path / "hf")  # a plain transformers folder + its processor config
    processor = {
        "image_processor_type": "CLIPImageProcessor",
        "image_mean": [0.1, 0.2, 0.3],
        "image_std": [1, 1, 1],
    }
    (tmp_path / "hf" / "preprocessor_config.json").write_text(json.dumps(processor))
    loaded = build_encoder(ViTConfig(name="clip", source=str(tmp_path / "hf"), input_size=64))
    assert loaded.mean.flatten().tolist() == pytest.approx([0.1, 0.2, 0.3])
    with torch.no_grad():
        ref = clip.model(pixel_values=loaded.encode_inputs(x)).last_hidden_state
    torch.testing.assert_close(loaded(x)["last"], _grid(ref, 1))


def test_folder_and_hub_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="missing: weights"):
        build_encoder(ViTConfig(name="dinov2", source=str(tmp_path / "empty")))
    with pytest.raises(WeightsUnavailableError, match="does not exist"):
        build_encoder(ViTConfig(name="siglip", source=str(tmp_path / "nowhere")))
    start = time.monotonic()
    with pytest.raises(WeightsUnavailableError, match="HF_HUB_OFFLINE=1.*hf download facebook/dinov2-base"):
        build_encoder(get_spec("dinov2").config("paper"))
    assert time.monotonic() - start < 5  # no network attempt


def test_input_errors():
    clip = _vit("clip")
    with pytest.raises(ValueError, match="float in \\[0, 1\\]"):
        clip(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="max=255"):
        clip(torch.full((1, 3, 64, 64), 255.0))
    with pytest.raises(ValueError, match="\\(N, 3, H, W\\)"):
        clip(torch.rand(3, 64, 64))
    with pytest.raises(ValueError, match="multiple of the patch size 8"):
        _vit("clip", input_size=60)
    with pytest.raises(ValueError, match="std=.* must be > 0"):
        ViTConfig(std=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="L12.*not produced"):
        _vit("dinov2").forward_inputs(clip.encode_inputs(_images(1)), maps=("L12",))


def test_dinov2_drives_the_policy():
    from robot_dift.constants import OBS_IMAGES, TASK
    from robot_dift.policy.policy import RobotDiftPolicy
    from robot_dift.presets import resolve_encoder, resolve_policy

    torch.manual_seed(0)
    config = resolve_policy("tiny", resolve_encoder("tiny", "dinov2"), freeze_encoder=True)
    policy = RobotDiftPolicy(config).eval()
    obs = {OBS_IMAGES: torch.randint(0, 256, (1, 2, 2, 3, 64, 64), dtype=torch.uint8), TASK: ["push"]}
    actions = policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))
    assert config.fpn.maps == ("L2", "L5", "L8", "L11") and actions.shape == (1, 8, 4)
