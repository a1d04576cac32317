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
from robot_dift.backbone.sd import check_model_folder, load_clip_text, load_sd_components
from robot_dift.backbone.text import CachedTextEncoder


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

    from robot_dift.encoders.extract import save_safetensors_canonical

    tensors = {"b": torch.randn(2, 3), "a": torch.arange(5, dtype=torch.float32)}
    meta = {f"k{i}": str(i) for i in range(6)}
    save_safetensors_canonical(tensors, tmp_path / "c.safetensors", meta)
    save_file(tensors, str(tmp_path / "s.safetensors"), metadata=meta)
    for name in ("c", "s"):
        with safe_open(str(tmp_path / f"{name}.safetensors"), framework="pt") as f:
            assert f.metadata() == meta
            for k, v in tensors.items():
                torch.testing.assert_close(f.get_tensor(k), v, rtol=0, atol=0)
