import json

import pytest
import torch

from robot_dift.backbone.baselines import (
    TINY_DINOV2_CONFIG,
    TINY_VIT_CONFIG,
    ClipVisionBackbone,
    DiftBackbone,
    DiftConfig,
    DinoV2Backbone,
    SiglipVisionBackbone,
)
from robot_dift.backbone.sd import TINY_UNET_CONFIG, TINY_VAE_CONFIG, tiny_text_config
from robot_dift.readout.s2fpn import S2FPN, FPNConfig


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models; spinning OpenMP threads crawl on a shared CPU
    yield
    torch.set_num_threads(previous)


def _images(n=2, size=64, seed=0):
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize(
    "cls, config, maps",
    [
        (DinoV2Backbone, TINY_DINOV2_CONFIG, ("L2", "L5", "L8", "L11")),
        (ClipVisionBackbone, TINY_VIT_CONFIG, ("last",)),
        (SiglipVisionBackbone, TINY_VIT_CONFIG, ("last",)),
    ],
)
def test_vit_maps_names_shapes_and_determinism(cls, config, maps):
    model = cls.from_config(config, image_size=64)
    assert model.maps == maps and model.map_channels() == {m: 32 for m in maps}
    with torch.no_grad():
        out = model(_images(size=48))  # resized to the model's 64 px: 8 x 8 patch grid of 8 px
        again = model(_images(size=48))
    assert list(out) == list(maps)
    for name in maps:
        assert out[name].shape == (2, 32, 8, 8)
        assert torch.equal(out[name], again[name])
    assert model.model.config._attn_implementation == "sdpa"


def test_dinov2_layers_are_block_outputs_after_layernorm():
    model = DinoV2Backbone.from_config(TINY_DINOV2_CONFIG, image_size=64, layers=(0, 11))
    x = _images()
    with torch.no_grad():
        maps = model(x)
        ref = model.model(pixel_values=model.pixel_values(x), output_hidden_states=True)
    # the last block's output after the final LayerNorm is Dinov2Model's own last_hidden_state
    last = ref.last_hidden_state[:, 1:].transpose(1, 2).reshape(2, 32, 8, 8)
    torch.testing.assert_close(maps["L11"], last)
    first = model.model.layernorm(ref.hidden_states[1])[:, 1:].transpose(1, 2).reshape(2, 32, 8, 8)
    torch.testing.assert_close(maps["L0"], first)
    with pytest.raises(ValueError, match="block indices in \\[0, 12\\)"):
        DinoV2Backbone(model.model, 64, layers=(2, 12))


def test_vit_normalisation_follows_the_processor_conventions():
    assert ClipVisionBackbone.default_mean[0] == pytest.approx(0.48145466)
    assert DinoV2Backbone.default_std[2] == pytest.approx(0.225)
    model = SiglipVisionBackbone.from_config(TINY_VIT_CONFIG, image_size=64)
    px = model.pixel_values(torch.ones(1, 3, 64, 64))
    assert torch.allclose(px, torch.ones_like(px))  # (1 - 0.5) / 0.5
    assert not hasattr(model.model, "head")  # SigLIP's pooling head is not built


def test_vit_from_pretrained_roundtrip_and_missing_weights(tmp_path):
    model = ClipVisionBackbone.from_config(TINY_VIT_CONFIG, image_size=64)
    model.model.save_pretrained(tmp_path / "clip")
    (tmp_path / "clip" / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_processor_type": "CLIPImageProcessor",
                "image_mean": [0.1, 0.2, 0.3],
                "image_std": [1, 1, 1],
            }
        )
    )
    loaded = ClipVisionBackbone.from_pretrained(tmp_path / "clip", image_size=64)
    assert loaded.mean.flatten().tolist() == pytest.approx([0.1, 0.2, 0.3])
    x = _images()
    with torch.no_grad():
        ref = model.model(pixel_values=loaded.pixel_values(x)).last_hidden_state
        got = loaded(x)["last"]
    torch.testing.assert_close(got, ref[:, 1:].transpose(1, 2).reshape(2, 32, 8, 8))

    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="missing: weights"):
        DinoV2Backbone.from_pretrained(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SiglipVisionBackbone.from_pretrained(tmp_path / "nowhere")
    with pytest.raises(OSError, match="huggingface-cli download facebook/dinov2-base"):
        DinoV2Backbone.from_pretrained("nobody-has/this-model")  # HF_HUB_OFFLINE=1 in tests


def test_vit_input_errors():
    model = ClipVisionBackbone.from_config(TINY_VIT_CONFIG, image_size=64)
    with pytest.raises(ValueError, match="float in \\[0, 1\\]"):
        model(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="max=255"):
        model(torch.full((1, 3, 64, 64), 255.0))
    with pytest.raises(ValueError, match="\\(N, 3, H, W\\)"):
        model(torch.rand(3, 64, 64))
    with pytest.raises(ValueError, match="multiple of the patch size 8"):
        ClipVisionBackbone.from_config(TINY_VIT_CONFIG, image_size=60)


def _tiny_dift(n=1, **kw):
    torch.manual_seed(0)
    return DiftBackbone.from_config(
        DiftConfig(ensemble_size=n, **kw),
        unet_config=TINY_UNET_CONFIG,
        vae_config=TINY_VAE_CONFIG,
        text_config=tiny_text_config(),
    )


def test_dift_maps_seeded_determinism_and_noise():
    dift = _tiny_dift()
    x, texts = _images(), ["push the button"] * 2
    with torch.no_grad():
        a = dift(x, texts, generator=torch.Generator().manual_seed(0))
        b = dift(x, texts, generator=torch.Generator().manual_seed(0))
        c = dift(x, texts, generator=torch.Generator().manual_seed(1))
    assert {k: tuple(v.shape) for k, v in a.items()} == {
        "us3": (2, 64, 4, 4),
        "us6": (2, 64, 8, 8),
        "us8": (2, 64, 8, 8),
    }
    assert dift.map_channels() == {"us3": 64, "us6": 64, "us8": 64}
    assert all(torch.equal(a[k], b[k]) for k in a)  # fixed generator: deterministic
    assert not torch.allclose(a["us8"], c["us8"])  # another noise draw: other features (stochastic)


def test_dift_input_is_the_noised_latent_at_t():
    dift = _tiny_dift()
    seen = {}
    handle = dift.unet.register_forward_pre_hook(
        lambda m, args, kwargs: seen.update(sample=args[0], t=args[1]), with_kwargs=True
    )
    x = _images()
    with torch.no_grad():
        dift(x, generator=torch.Generator().manual_seed(4))
    handle.remove()
    z0 = dift.latents(x)
    eps = torch.randn(z0.shape, generator=torch.Generator().manual_seed(4))
    abar = dift.scheduler.alphas_cumprod[261]
    torch.testing.assert_close(seen["sample"], abar.sqrt() * z0 + (1 - abar).sqrt() * eps)  # DDPM Eq. 4
    assert seen["t"].tolist() == [261, 261]


def test_dift_ensemble_averages_noise_draws_in_one_pass():
    single, ensemble = _tiny_dift(1), _tiny_dift(8)  # same seed: same weights
    batches = []
    handle = ensemble.unet.register_forward_pre_hook(lambda m, args: batches.append(args[0].shape[0]))
    x = _images(1)

    def spread(model):
        with torch.no_grad():
            draws = torch.stack(
                [model(x, generator=torch.Generator().manual_seed(s))["us8"] for s in range(4)]
            )
        return float(draws.std(0).mean())

    s1, s8 = spread(single), spread(ensemble)
    handle.remove()
    assert batches == [8] * 4  # 8 draws of the one image, batched
    assert 0.25 < s8 / s1 < 0.45  # averaging 8 draws: spread / sqrt(8) (measured 0.357, ideal 0.354)


def test_dift_feeds_the_s2fpn_and_validates_config(tmp_path):
    dift = _tiny_dift()
    fpn = S2FPN(FPNConfig(width=32, groups=8), dift.map_channels())
    with torch.no_grad():
        assert fpn(dift(_images())).shape == (2, 32, 8, 8)
    with pytest.raises(ValueError, match="ensemble_size=0"):
        DiftConfig(ensemble_size=0)
    with pytest.raises(ValueError, match="unknown U-Net map"):
        DiftConfig(maps=("us99",))
    with pytest.raises(ValueError, match="timestep=1000 must be < the scheduler's 1000"):
        _tiny_dift(timestep=1000)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        DiftBackbone.from_pretrained(tmp_path / "nowhere")
    (tmp_path / "sd" / "unet").mkdir(parents=True)
    with pytest.raises(
        FileNotFoundError, match="missing: unet/config.json, unet/<weights>.*vae/ \\(missing folder\\)"
    ):
        DiftBackbone.from_pretrained(tmp_path / "sd")


@pytest.mark.parametrize("name", ["dinov2", "dift"])
def test_baselines_drive_the_policy_unchanged(name):
    from robot_dift.constants import OBS_IMAGES, TASK
    from robot_dift.policy.policy import PolicyConfig, RobotDiftPolicy

    if name == "dinov2":
        backbone = DinoV2Backbone.from_config(TINY_DINOV2_CONFIG, image_size=64)
    else:
        backbone = _tiny_dift()
    fpn = FPNConfig(maps=backbone.maps, width=32, groups=8)  # L2/L5/L8/L11 (equal sizes) or us3/us6/us8
    policy = RobotDiftPolicy(PolicyConfig(preset="tiny", fpn=fpn), backbone=backbone.freeze()).eval()
    obs = {OBS_IMAGES: torch.randint(0, 256, (1, 2, 2, 3, 64, 64), dtype=torch.uint8), TASK: ["push"]}
    with torch.no_grad():
        actions = policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))
    assert actions.shape == (1, 8, 4) and torch.isfinite(actions).all()
