"""`robot-dift pretrain-teacher`: a 2-step run loads like SD2.1, scaling factor from data, resume, errors."""

import json

import numpy as np
import pytest
import torch

from robot_dift.data import Episode, open_dataset, write_robomimic_hdf5
from robot_dift.data.windows import resize_frames
from robot_dift.teacher import REPORT_FILE, SAMPLES_FILE, SOURCE_FILE, TeacherConfig, pretrain_teacher
from robot_dift.teacher.diffusion import latent_scaling_factor, vae_loss
from robot_dift.teacher.phase import lr_factor
from robot_dift.train.runner import checkpoint_dirs

TINY = dict(
    image_size=32,
    vae_steps=2,
    unet_steps=4,
    vae_batch_size=4,
    unet_batch_size=4,
    eval_frames=8,
    eval_timesteps=(10, 500),
    num_samples=2,
    sample_steps=2,
    checkpoint_every_s=3600.0,
)


def _scene(T, seed):
    """(T, 40, 40, 3) uint8 frames: a coloured square moving over a gradient (structure, not noise)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:40, :40]
    base = np.stack([xx * 6, yy * 6, np.full_like(xx, 80)], -1).astype(np.uint8)
    out = np.repeat(base[None], T, 0)
    for t in range(T):
        y, x = rng.integers(0, 30, size=2)
        out[t, y : y + 10, x : x + 10] = rng.integers(0, 256, size=3, dtype=np.uint8)
    return out


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("teacher_data") / "demos.hdf5"
    eps = [
        Episode(
            actions=np.zeros((6, 4), np.float32),
            images={"corner": _scene(6, i), "gripperPOV": _scene(6, 10 + i)},
            instruction=["press the button down from above", "pull the drawer open by its handle"][i % 2],
        )
        for i in range(4)
    ]
    env_args = {"env_name": "multi", "type": "metaworld", "env_kwargs": {}}
    write_robomimic_hdf5(path, eps, env_args=env_args)
    return path


@pytest.fixture(scope="module")
def teacher(demos, tmp_path_factory):
    return pretrain_teacher([demos], tmp_path_factory.mktemp("teacher") / "out", progress=False, **TINY)


def test_folder_loads_like_sd21_and_gives_feature_maps(teacher):
    from robot_dift.backbone.sd import load_clip_text, load_sd_components
    from robot_dift.encoders import build_encoder
    from robot_dift.encoders.robot_dift import RobotDiftConfig

    comps = load_sd_components(teacher)
    assert comps.unet.config.sample_size == 8 and comps.vae.config.sample_size == 32
    assert (
        comps.scheduler.config.beta_schedule == "scaled_linear"
        and comps.scheduler.config.num_train_timesteps == 1000
    )
    source = json.loads((teacher / SOURCE_FILE).read_text())
    assert source["kind"] == "tiny-teacher" and source["steps"] == {"vae": 2, "unet": 4}
    tokenizer, text = load_clip_text(teacher / "clip_text")
    assert text.config.hidden_size == 64 and tokenizer("hi").input_ids

    encoder = build_encoder(RobotDiftConfig(source=str(teacher))).eval()  # the Student starts from it
    assert encoder.input_size == 32  # the teacher's VAE resolution
    images = torch.rand(3, 3, 32, 32)  # (N, 3, H, W) in [0, 1]
    with torch.no_grad():
        maps = encoder(images, ["press the button down from above"] * 3)
    assert list(maps) == ["us3", "us6", "us8"]
    assert maps["us8"].shape == (3, 64, 4, 4) and maps["us3"].shape == (3, 64, 2, 2)
    assert all(torch.isfinite(m).all() for m in maps.values())

    report = json.loads((teacher / REPORT_FILE).read_text())
    held = report["held_out"]
    assert np.isfinite(held["recon_mse"]) and held["frames"] == 8
    d = held["denoise_loss"]
    assert len(d["teacher"]) == len(d["random_unet"]) == 2 and all(np.isfinite(d["teacher"]))
    assert d["shipped"] in ("ema", "raw") and d["teacher"] == d[f"teacher_{d['shipped']}"]
    assert report["vae"]["steps"] == 2 and len(report["vae"]["curve"]) == 2
    assert set(report["wall_time_s"]) >= {"data", "vae", "latents", "unet", "eval", "total"}
    assert (teacher / SAMPLES_FILE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not teacher.with_name(teacher.name + ".partial").exists()  # finished: checkpoints removed


def test_scaling_factor_is_one_over_std_of_training_latents(teacher, demos):
    from robot_dift.backbone.sd import load_sd_components

    vae = load_sd_components(teacher).vae
    sf = vae.config.scaling_factor
    assert sf != pytest.approx(0.18215)
    source = json.loads((teacher / SOURCE_FILE).read_text())
    assert sf == pytest.approx(source["scaling_factor"])
    held = set(source["data"][0]["held_out_episodes"])
    reader = open_dataset(demos)
    frames = torch.cat(
        [
            resize_frames(reader.read_images(i, cam), (32, 32))
            for i in range(reader.num_episodes)
            if i not in held
            for cam in reader.camera_keys
        ]
    )  # (N, 3, 32, 32) uint8
    with torch.no_grad():
        z = vae.encode(frames.float() / 127.5 - 1).latent_dist.mode()  # unscaled
    assert float(z.std()) * sf == pytest.approx(1.0, rel=1e-2)  # training encoded them in bf16


def test_interrupted_run_resumes_and_continues_to_more_steps(demos, tmp_path, teacher, monkeypatch):
    from safetensors.torch import load_file

    import robot_dift.teacher.pretrain as tp

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(tp, "save_samples_png", interrupt)  # dies after both stages, before the folder
    with pytest.raises(KeyboardInterrupt):
        pretrain_teacher([demos], tmp_path / "t", progress=False, **dict(TINY, unet_steps=2))
    assert not (tmp_path / "t").exists() and checkpoint_dirs(tmp_path / "t.partial" / "unet")
    monkeypatch.undo()

    # the same command with more U-Net steps continues from the checkpoints instead of restarting
    out = pretrain_teacher([demos], tmp_path / "t", progress=False, keep_checkpoints=True, **TINY)
    report = json.loads((out / REPORT_FILE).read_text())
    assert report["vae"]["resumed_from"] == 2 and report["vae"]["steps"] == 2  # the VAE was not retrained
    assert report["unet"]["resumed_from"] == 2 and report["unet"]["steps"] == 4
    assert len(report["unet"]["curve"]) == 4  # the loss log spans both runs
    # ... and ends with exactly the weights of the uninterrupted 4-step run
    wa = load_file(str(out / "unet" / "diffusion_pytorch_model.safetensors"))
    wb = load_file(str(teacher / "unet" / "diffusion_pytorch_model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wb)

    # a resume with other content (here the seed) is refused, naming what differs
    with pytest.raises(ValueError, match="differs in: content"):
        pretrain_teacher([demos], out, progress=False, overwrite=True, **dict(TINY, seed=5))


def test_held_out_curves_every_n_steps_leave_the_weights_bitwise_unchanged(demos, tmp_path, teacher):
    from safetensors.torch import load_file

    from robot_dift.teacher import format_report
    from robot_dift.teacher.report import HELD_OUT_PNG

    out = pretrain_teacher([demos], tmp_path / "c", progress=False, held_out_every=3, **TINY)
    report = json.loads((out / REPORT_FILE).read_text())
    v, u, held = report["vae"], report["unet"], report["held_out"]
    assert [p[0] for p in v["held_out_curve"]] == [0, 2]  # every 3 steps from the start, and the last
    assert [p[0] for p in u["held_out_curve"]] == [p[0] for p in u["held_out_curve_ema"]] == [0, 3, 4]
    assert v["held_out_curve_columns"] == ["step", "recon_mse"]
    assert u["held_out_curve_columns"] == ["step", "t10", "t500", "mean"]
    points = v["held_out_curve"] + u["held_out_curve"] + u["held_out_curve_ema"]
    assert all(np.isfinite(p[1:]).all() for p in points)
    # beside them, the trivial baselines of the final check
    random_unet = held["denoise_loss"]["random_unet"]
    assert v["held_out_baselines"] == {"mean_frame_mse": held["mean_frame_mse"]}
    assert u["held_out_baselines"]["random_unet"] == pytest.approx([*random_unet, np.mean(random_unet)])
    assert u["held_out_baselines"]["zero_prediction"] == 1.0
    # the U-Net's curve starts at the random U-Net it was trained from and ends at the final check
    # (the same frames and noise); the VAE's ends at it up to the latents' bf16 encoding
    for curve in (u["held_out_curve"], u["held_out_curve_ema"]):
        assert curve[0][1:3] == pytest.approx(random_unet, abs=1e-5)
    assert u["held_out_curve"][-1][1:3] == pytest.approx(held["denoise_loss"]["teacher_raw"], abs=1e-5)
    assert u["held_out_curve_ema"][-1][1:3] == pytest.approx(held["denoise_loss"]["teacher_ema"], abs=1e-5)
    assert v["held_out_curve"][-1][1] == pytest.approx(held["recon_mse"], rel=1e-2)
    assert (out / HELD_OUT_PNG).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "held-out curves every 3 steps" in format_report(report)

    # ... and the weights are bitwise those of the same run without the curves
    for part in ("unet", "vae"):
        wa = load_file(str(out / part / "diffusion_pytorch_model.safetensors"))
        wb = load_file(str(teacher / part / "diffusion_pytorch_model.safetensors"))
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wb)
    plain = json.loads((teacher / REPORT_FILE).read_text())
    assert "held_out_curve" not in plain["vae"] and not (teacher / HELD_OUT_PNG).exists()  # off by default


def test_bad_arguments_fail_clearly(demos, tmp_path, teacher):
    with pytest.raises(ValueError, match="image_size=48"):
        TeacherConfig(image_size=48)
    with pytest.raises(ValueError, match="vae_precision='fp16'"):
        TeacherConfig(vae_precision="fp16")
    with pytest.raises(ValueError, match="did you mean|Did you mean"):
        TeacherConfig(random_layout_frames=10, random_layout_tasks=("reach-v2",))
    with pytest.raises(TypeError, match="did you mean 'unet_steps'"):
        pretrain_teacher([demos], tmp_path / "x", unet_step=3)
    with pytest.raises(FileNotFoundError, match="nope.hdf5"):
        pretrain_teacher([tmp_path / "nope.hdf5"], tmp_path / "x")
    with pytest.raises(TypeError, match="list of paths"):
        pretrain_teacher(str(demos), tmp_path / "x")
    with pytest.raises(FileExistsError, match="overwrite"):
        pretrain_teacher([demos], teacher, **TINY)


def test_cli_refuses_the_paper_preset_and_bad_values(demos, tmp_path, capsys):
    from robot_dift.cli import main

    assert (
        main(["pretrain-teacher", "--data", str(demos), "--out", str(tmp_path / "o"), "--preset", "paper"])
        == 2
    )
    assert "Stable Diffusion 2.1" in capsys.readouterr().err
    assert main(["pretrain-teacher", "--data", str(demos), "--out", str(tmp_path / "o"), "--size", "50"]) == 2
    assert "image_size=50" in capsys.readouterr().err
    args = ["pretrain-teacher", "--data", str(demos), "--out", str(tmp_path / "o"), "--held-out-every", "0"]
    assert main(args) == 2
    assert capsys.readouterr().err == (
        "robot-dift pretrain-teacher: error: --held-out-every must be a positive number of steps, got 0\n"
    )
    with pytest.raises(ValueError, match="held_out_every=-2"):
        TeacherConfig(held_out_every=-2)
    with pytest.raises(SystemExit):
        main(["pretrain-teacher", "--help"])
    assert "stand-in for Stable Diffusion 2.1" in capsys.readouterr().out


def test_pure_functions_by_hand():
    assert (
        lr_factor(0, 4) == 0.25
        and lr_factor(3, 4) == 1.0
        and lr_factor(100, 4) == 1.0
        and lr_factor(0, 0) == 1.0
    )
    x = torch.zeros(2, 3, 2, 2)
    recon = torch.full_like(x, 0.5)
    loss, mse, kl = vae_loss(recon, x, torch.tensor([12.0, 36.0]), kl_weight=0.5)
    assert float(mse) == pytest.approx(0.25) and float(kl) == pytest.approx(24.0)
    assert float(loss) == pytest.approx(0.25 + 0.5 * 24.0 / 12)  # KL over the 3*2*2 pixel elements
    z = torch.tensor([1.0, -1.0, 3.0, -3.0])
    assert latent_scaling_factor(z) == pytest.approx(1.0 / float(z.std()))
    with pytest.raises(RuntimeError, match="std"):
        latent_scaling_factor(torch.zeros(4))


def test_frames_from_hdf5_and_lerobot_together(demos, tmp_path):
    from robot_dift.data import episodes_from_reader, write_lerobot_v3
    from robot_dift.teacher.frames import build_frame_set
    from robot_dift.teacher.pretrain import teacher_manifest

    lerobot = tmp_path / "lerobot"
    write_lerobot_v3(lerobot, episodes_from_reader(open_dataset(demos)), fps=10)
    config = TeacherConfig(image_size=32, frame_stride=2)
    fs = build_frame_set([demos, lerobot], config, progress=False)
    # 2 sources x 4 episodes x 2 cameras x 3 frames (stride 2 of 6), resized to 32 px
    assert fs.frames.shape == (48, 3, 32, 32) and fs.frames.dtype == torch.uint8
    assert [s["kind"] for s in fs.sources] == ["dataset", "dataset"]
    assert fs.captions == ["press the button down from above", "pull the drawer open by its handle"]
    assert 0 < int(fs.is_val.sum()) < 48 and fs.is_val.sum() == sum(s["held_out_frames"] for s in fs.sources)
    # the same frames through both formats (MP4 is lossy: close, not equal)
    half = len(fs.frames) // 2
    err = (fs.frames[:half].float() - fs.frames[half:].float()).abs().mean()
    assert float(err) < 12.0
    # the resume manifest changes when a dataset is rewritten
    before = teacher_manifest(config, [demos, lerobot])
    (lerobot / "meta" / "info.json").write_text((lerobot / "meta" / "info.json").read_text() + " ")
    assert teacher_manifest(config, [demos, lerobot])["datasets"] != before["datasets"]
