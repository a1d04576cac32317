import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from robot_dift.backbone.latents import LatentEncoder, to_signed_unit
from robot_dift.backbone.robot_dift import BACKBONE_WEIGHTS, RobotDiftBackbone
from robot_dift.backbone.sd import check_model_folder, load_clip_text, load_sd_components
from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.constants import ACTION, OBS_IMAGES, TASK
from robot_dift.policy.policy import PolicyConfig, RobotDiftPolicy


def test_image_ranges_are_explicit():
    u8 = torch.randint(0, 256, (2, 3, 8, 8), dtype=torch.uint8)
    ref = to_signed_unit(u8, "uint8")
    assert torch.allclose(to_signed_unit(u8.float() / 255, "0_1"), ref, atol=1e-6)
    assert torch.allclose(to_signed_unit(ref, "-1_1"), ref)
    with pytest.raises(ValueError, match="uint8"):
        to_signed_unit(u8.float(), "uint8")
    with pytest.raises(ValueError, match="max=255"):
        to_signed_unit(u8.float(), "0_1")
    with pytest.raises(ValueError, match="min=-1"):
        to_signed_unit(ref, "0_1")
    with pytest.raises(ValueError, match="floating"):
        to_signed_unit(u8, "0_1")
    with pytest.raises(ValueError, match="allowed"):
        to_signed_unit(u8, "0_255")
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\)"):
        to_signed_unit(u8[:, :1], "uint8")


def test_latents_are_posterior_mode_times_scaling(tiny_components):
    enc = LatentEncoder(tiny_components.vae)
    x = torch.rand(2, 3, 64, 64)
    z = enc(x, "0_1")
    with torch.no_grad():
        mean = tiny_components.vae.encode(x * 2 - 1).latent_dist.mean
    assert z.shape == (2, 4, 16, 16)
    assert torch.equal(z, mean * tiny_components.vae.config.scaling_factor)
    assert torch.equal(z, enc(x, "0_1"))  # deterministic


def test_text_embeddings_computed_once_per_caption(tiny_components):
    text = CachedTextEncoder(tiny_components.tokenizer, tiny_components.text_encoder)
    calls = []
    h = text.text_model.register_forward_hook(lambda m, i, o: calls.append(i))
    a = text(["push", "pull", "push"])
    b = text(["pull", "push", "push", "push"])
    h.remove()
    assert a.shape == (3, 77, 64) and len(calls) == 1 and text.cache_size == 2
    assert torch.equal(a[0], b[1]) and torch.equal(a[1], b[0])
    with pytest.raises(TypeError):
        text("push")


def test_save_pretrained_folder_loads_through_the_paper_path(tmp_path, tiny_components):
    tiny_components.save_pretrained(tmp_path / "sd")
    loaded = load_sd_components(tmp_path / "sd")  # the exact function the paper preset calls with the hub id
    for a, b in zip(loaded.unet.parameters(), tiny_components.unet.parameters(), strict=False):
        assert torch.equal(a, b)
    assert loaded.scheduler.config.beta_schedule == "scaled_linear"
    tokenizer, model = load_clip_text(tmp_path / "sd", subfolder=None)  # text_encoder/ + tokenizer/ layout
    assert model.config.hidden_size == 64


def test_missing_or_incomplete_folder_names_what_is_missing(tmp_path, tiny_components):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_sd_components(tmp_path / "nope")
    tiny_components.save_pretrained(tmp_path / "sd")
    shutil.rmtree(tmp_path / "sd" / "vae")
    (tmp_path / "sd" / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    with pytest.raises(FileNotFoundError) as err:
        load_sd_components(tmp_path / "sd")
    assert "vae/ (missing folder)" in str(err.value) and "unet/<weights>" in str(err.value)
    check_model_folder(tmp_path / "sd", ("text_encoder", "tokenizer", "scheduler"))  # the intact parts pass


def _policy(**kw):
    return RobotDiftPolicy(PolicyConfig(preset="tiny", **kw))


def _obs(b=2, views=2):
    g = torch.Generator().manual_seed(0)
    return {
        OBS_IMAGES: torch.randint(0, 256, (b, 2, views, 3, 64, 64), dtype=torch.uint8, generator=g),
        TASK: ["press the button", "insert the peg"][:b],
    }


def test_backbone_export_has_no_teacher_or_heads_and_reloads(tmp_path):
    policy = _policy().eval()
    policy.save_backbone(tmp_path / "bb")
    files = sorted(
        p.relative_to(tmp_path / "bb").as_posix() for p in (tmp_path / "bb").rglob("*") if p.is_file()
    )
    assert not any("teacher" in f or "head" in f for f in files), files
    extra = load_file(str(tmp_path / "bb" / BACKBONE_WEIGHTS))
    assert set(extra) == {"student.timestep"} | {f"s2fpn.{k}" for k in policy.fpn.state_dict()}
    with safe_open(str(tmp_path / "bb" / "unet" / "diffusion_pytorch_model.safetensors"), "pt") as f:
        n_unet = len(list(f.keys()))
    assert n_unet == len(policy.backbone.student.unet.state_dict())  # exactly one U-Net: the Student
    backbone, fpn_cfg, fpn_state = RobotDiftBackbone.from_pretrained(tmp_path / "bb")
    backbone.eval()
    images = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        a = policy.backbone(images, ["a", "b", "c"])
        b = backbone(images, ["a", "b", "c"])
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert fpn_cfg["maps"] == ["us3", "us6", "us8"]
    assert all(torch.equal(fpn_state[k], v) for k, v in policy.fpn.state_dict().items())
    with pytest.raises(FileNotFoundError, match="robot_dift_backbone"):
        RobotDiftBackbone.from_pretrained(tmp_path)


def test_policy_roundtrip_same_actions(tmp_path):
    policy = _policy().eval()
    policy.set_normalization(
        torch.tensor([-2.0, -1, 0, 0]), torch.tensor([2.0, 1, 1, 0])
    )  # incl. a constant dim
    obs = _obs()
    a = policy.predict_action_chunk(obs, torch.Generator().manual_seed(7))
    policy.save_pretrained(tmp_path / "pol")
    cfg = json.loads((tmp_path / "pol" / "policy_config.json").read_text())
    assert cfg["n_obs_steps"] == 2 and cfg["horizon"] == 16 and cfg["n_action_steps"] == 8
    from robot_dift.policy import load_policy

    reloaded = load_policy(tmp_path / "pol")
    b = reloaded.predict_action_chunk(obs, torch.Generator().manual_seed(7))
    assert a.shape == (2, 8, 4) and torch.equal(a, b)
    assert torch.all(a[..., 3] == 0)  # constant action dim comes back exactly


def test_executed_slice_is_diffusion_policy_s():
    policy = _policy(n_obs_steps=2, horizon=16, n_action_steps=8).eval()
    obs = _obs(1)
    traj = policy.predict_trajectory(obs, torch.Generator().manual_seed(1))
    chunk = policy.predict_action_chunk(obs, torch.Generator().manual_seed(1))
    assert torch.equal(chunk, traj[:, 1:9])


def test_policy_input_errors():
    policy = _policy()
    obs = _obs()
    with pytest.raises(ValueError, match="To=2, V=2"):
        policy.predict_action_chunk({**obs, OBS_IMAGES: obs[OBS_IMAGES][:, :, :1]})
    with pytest.raises(ValueError, match="uint8"):
        policy.predict_action_chunk({**obs, OBS_IMAGES: obs[OBS_IMAGES].float()})
    with pytest.raises(ValueError, match="instruction"):
        policy.predict_action_chunk({OBS_IMAGES: obs[OBS_IMAGES], TASK: "one string"})
    with pytest.raises(ValueError, match="exceeds"):
        PolicyConfig(n_obs_steps=2, horizon=8, n_action_steps=8)
    with pytest.raises(KeyError, match="did you mean 'tiny'"):
        PolicyConfig(preset="tin")


def test_one_student_pass_serves_policy_and_alignment():
    policy = _policy().train()
    calls = []
    h = policy.backbone.student.unet.register_forward_hook(lambda *a: calls.append(1))
    h2 = policy.backbone.student.unet.mid_block.register_forward_hook(lambda *a: calls.append("mid"))
    batch = {**_obs(), ACTION: torch.randn(2, 16, 4)}
    loss, feats = policy.compute_loss(batch, extra_maps=("mid", "us10"))
    h.remove()
    h2.remove()
    assert calls == ["mid"]  # one pass (early-stopped, so the U-Net's own forward hook never fires)
    assert set(feats["maps"]) == {"us3", "us6", "us8", "mid", "us10"}
    assert feats["z0"].shape == (2 * 2 * 2, 4, 16, 16)
    loss.backward()
    assert policy.backbone.student.timestep.grad is not None


def test_frozen_backbone_stays_frozen():
    policy = _policy(freeze_backbone=True)
    policy.train()
    assert not policy.backbone.training and not any(p.requires_grad for p in policy.backbone.parameters())
    assert policy.fpn.training


def test_extract_cli(tmp_path):
    from PIL import Image

    for i in range(2):
        Image.fromarray((np.random.rand(48, 40, 3) * 255).astype("uint8")).save(tmp_path / f"im{i}.png")
    out = tmp_path / "f.safetensors"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "robot_dift.cli",
            "extract",
            str(tmp_path / "im0.png"),
            str(tmp_path / "im1.png"),
            "--maps",
            "us3,us6,us8,us10",
            "--prompt",
            "press",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    feats = load_file(str(out))
    assert {k: tuple(v.shape) for k, v in feats.items()} == {
        "us3": (2, 64, 4, 4),
        "us6": (2, 64, 8, 8),
        "us8": (2, 64, 8, 8),
        "us10": (2, 32, 16, 16),
    }
    assert "us10" in res.stdout and "(2, 32, 16, 16)" in res.stdout
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "robot_dift.cli",
            "extract",
            str(tmp_path / "im0.png"),
            "--maps",
            "us3,up2",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "up2" in bad.stderr and "us10" in bad.stderr


def test_extract_gives_byte_identical_files(tmp_path, capsys):
    from PIL import Image

    from robot_dift.cli import main

    Image.fromarray((np.random.rand(20, 24, 3) * 255).astype("uint8")).save(tmp_path / "im.png")
    outs = [tmp_path / f"run{i}.safetensors" for i in range(2)]
    for out in outs:
        args = [
            "extract",
            str(tmp_path / "im.png"),
            "--maps",
            "us10,us3,mid",
            "--prompt",
            "p",
            "--out",
            str(out),
        ]
        assert main(args) == 0
    capsys.readouterr()
    blobs = [out.read_bytes() for out in outs]
    assert blobs[0] == blobs[1]
    n = int.from_bytes(blobs[0][:8], "little")
    assert n % 8 == 0
    header = json.loads(blobs[0][8 : 8 + n])
    assert list(header) == sorted(header) and list(header["__metadata__"]) == sorted(header["__metadata__"])
    with safe_open(str(outs[0]), framework="pt") as f:
        assert f.metadata()["maps"] == "us10,us3,mid" and f.metadata()["prompt"] == "p"
        assert sorted(f.keys()) == ["mid", "us10", "us3"]
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically, nothing left behind


def test_canonical_safetensors_loads_like_save_file(tmp_path):
    from safetensors.torch import save_file

    from robot_dift.backbone.extract import save_safetensors_canonical

    tensors = {"b": torch.randn(2, 3), "a": torch.arange(5, dtype=torch.float32)}
    meta = {f"k{i}": str(i) for i in range(6)}
    save_safetensors_canonical(tensors, tmp_path / "c.safetensors", meta)
    save_file(tensors, str(tmp_path / "s.safetensors"), metadata=meta)
    for name in ("c", "s"):
        with safe_open(str(tmp_path / f"{name}.safetensors"), framework="pt") as f:
            assert f.metadata() == meta
            for k, v in tensors.items():
                torch.testing.assert_close(f.get_tensor(k), v, rtol=0, atol=0)


def test_cached_latents_give_the_same_actions_as_images():
    policy = _policy().eval()
    obs = _obs()
    latents = policy.encode_latents(obs[OBS_IMAGES])  # (B, To, V, 4, 16, 16)
    assert latents.shape == (2, 2, 2, 4, 16, 16)
    from robot_dift.constants import OBS_LATENTS

    a = policy.predict_trajectory(obs, torch.Generator().manual_seed(3))
    b = policy.predict_trajectory({OBS_LATENTS: latents, TASK: obs[TASK]}, torch.Generator().manual_seed(3))
    assert torch.allclose(a, b, atol=1e-5)


def test_dp_resnet_reference_policy_roundtrip(tmp_path):
    policy = _policy(encoder="dp_resnet", resnet_width=16).eval()
    assert policy.fpn is None and policy.backbone.map_channels() == {"res4": 128}
    obs = _obs()
    a = policy.predict_action_chunk(obs, torch.Generator().manual_seed(2))
    policy.train()
    loss, _ = policy.compute_loss({**obs, ACTION: torch.randn(2, 16, 4)})
    loss.backward()
    assert policy.backbone.stem[0].weight.grad is not None  # trained from scratch
    policy.eval().save_pretrained(tmp_path / "dp")
    assert not (tmp_path / "dp" / "backbone").exists()
    from robot_dift.policy import load_policy

    b = load_policy(tmp_path / "dp").predict_action_chunk(obs, torch.Generator().manual_seed(2))
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="encoder"):
        PolicyConfig(encoder="resnet50")


def test_cached_student_maps_give_the_same_actions_as_images():
    from robot_dift.constants import OBS_FEATURES

    policy = _policy(freeze_backbone=True).eval()
    obs = _obs()
    tasks_per_image = [t for t in obs[TASK] for _ in range(2 * 2)]
    maps = policy.backbone(policy_images(policy, obs), tasks_per_image)
    cached = {k: m.reshape(2, 2, 2, *m.shape[1:]) for k, m in maps.items()}  # (B, To, V, C, H, W)
    a = policy.predict_trajectory(obs, torch.Generator().manual_seed(4))
    b = policy.predict_trajectory({OBS_FEATURES: cached, TASK: obs[TASK]}, torch.Generator().manual_seed(4))
    assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(KeyError, match="us8"):
        policy.predict_trajectory({OBS_FEATURES: {"us3": cached["us3"]}, TASK: obs[TASK]})


def policy_images(policy, obs):
    from robot_dift.policy.policy import preprocess_images

    return preprocess_images(obs[OBS_IMAGES], policy.image_size).flatten(0, 2)  # (B To V, 3, S, S)
