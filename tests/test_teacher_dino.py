"""`robot-dift pretrain-encoder --objective dino`: the DINO loss by hand, centering, schedules, crops,
a 2-step run that exports a loadable `dinov2` folder, and resume equal to uninterrupted."""

import json
import math

import numpy as np
import pytest
import torch

from robot_dift.data import Episode, write_robomimic_hdf5
from robot_dift.teacher.crops import MultiCropConfig, hsv_to_rgb, multi_crop, resized_crop_grid, rgb_to_hsv
from robot_dift.teacher.dino import (
    DinoConfig,
    DinoHead,
    cosine_schedule,
    dino_loss,
    lr_warmup_cosine,
    teacher_momentum,
    teacher_temperature,
    updated_center,
)
from robot_dift.teacher.encoder import REPORT_FILE, EncoderPretrainConfig, pretrain_encoder
from robot_dift.train.runner import checkpoint_dirs

TINY_ARCH = dict(
    hidden_size=16, num_hidden_layers=2, num_attention_heads=2, intermediate_size=32, patch_size=8
)
TINY_DINO = DinoConfig(
    out_dim=32,
    hidden_dim=32,
    bottleneck_dim=8,
    crops=MultiCropConfig(global_size=32, local_size=16, n_local=2),
)
TINY = dict(
    image_size=32,
    arch=TINY_ARCH,
    dino=TINY_DINO,
    batch_size=4,
    eval_every=2,
    eval_frames=4,
    knn_train_frames=16,
)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """4 episodes x 2 cameras x 6 frames: a coloured square moving over a gradient."""
    path = tmp_path_factory.mktemp("dino_data") / "demos.hdf5"
    yy, xx = np.mgrid[:40, :40]
    base = np.stack([xx * 6, yy * 6, np.full_like(xx, 80)], -1).astype(np.uint8)

    def scene(seed):
        rng = np.random.default_rng(seed)
        out = np.repeat(base[None], 6, 0)
        for t in range(6):
            y, x = rng.integers(0, 30, size=2)
            out[t, y : y + 10, x : x + 10] = rng.integers(0, 256, size=3, dtype=np.uint8)
        return out

    eps = [
        Episode(
            actions=np.zeros((6, 4), np.float32),
            images={"corner": scene(i), "gripperPOV": scene(10 + i)},
            instruction=["press the button", "open the drawer"][i % 2],
        )
        for i in range(4)
    ]
    write_robomimic_hdf5(path, eps, env_args={"env_name": "multi", "type": "metaworld", "env_kwargs": {}})
    return path


def test_dino_loss_by_hand():
    # 2 samples, K = 3; two global views (the teacher's) and one local view
    t = [torch.tensor([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]), torch.tensor([[0.0, 0.0, 1.0], [1.0, 1.0, 0.0]])]
    s = [
        torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        torch.tensor([[0.0, 0.3, 0.0], [0.2, 0.0, 0.1]]),
        torch.tensor([[0.0, 0.0, 0.4], [0.1, 0.1, 0.1]]),
    ]
    center = torch.tensor([[0.5, 0.0, -0.5]])
    tt, ts = 0.5, 0.25

    def softmax(row, temp, c=(0.0, 0.0, 0.0)):
        e = [math.exp((x - ci) / temp) for x, ci in zip(row, c, strict=True)]
        return [v / sum(e) for v in e]

    def h(p, q):  # cross-entropy -sum p log q
        return -sum(a * math.log(b) for a, b in zip(p, q, strict=True))

    expected, pairs = 0.0, 0
    for i in range(2):
        for v in range(3):
            if v == i:
                continue
            rows = [
                h(softmax(t[i][b].tolist(), tt, center[0].tolist()), softmax(s[v][b].tolist(), ts))
                for b in range(2)
            ]
            expected += sum(rows) / 2
            pairs += 1
    got = dino_loss(s, t, center, student_temp=ts, teacher_temp=tt)
    assert pairs == 4 and float(got) == pytest.approx(expected / pairs, rel=1e-6)
    # the teacher side carries no gradient
    tg, sg = [x.clone().requires_grad_() for x in t], [x.clone().requires_grad_() for x in s]
    dino_loss(sg, tg, center, ts, tt).backward()
    assert all(x.grad is None for x in tg) and all(x.grad is not None for x in sg)


def test_center_update_is_an_ema_of_batch_means():
    c = torch.tensor([[1.0, 0.0, 0.0]])
    out = [torch.tensor([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]), torch.tensor([[0.0, 0.0, 0.0], [4.0, 4.0, 4.0]])]
    new = updated_center(c, out, momentum=0.9)  # batch mean over both views: (2, 2, 2)
    assert torch.allclose(new, torch.tensor([[0.9 + 0.2, 0.2, 0.2]]))


def test_schedules_at_their_endpoints():
    assert teacher_momentum(0, 100) == pytest.approx(0.996) and teacher_momentum(99, 100) == pytest.approx(
        1.0
    )
    m = [teacher_momentum(k, 100) for k in range(100)]
    assert all(a <= b for a, b in zip(m, m[1:], strict=False))
    cfg = DinoConfig(warmup_teacher_temp=0.04, teacher_temp=0.07)  # the paper: 0.04 -> 0.07 over 30 %
    assert teacher_temperature(0, 100, cfg) == pytest.approx(0.04)
    assert teacher_temperature(29, 100, cfg) == pytest.approx(0.07)
    assert teacher_temperature(30, 100, cfg) == teacher_temperature(99, 100, cfg) == pytest.approx(0.07)
    assert teacher_temperature(15, 100, cfg) == pytest.approx(0.04 + 0.03 * 15 / 29)
    assert (
        lr_warmup_cosine(0, 100, 10, 0.01) == pytest.approx(0.1) and lr_warmup_cosine(9, 100, 10, 0.01) == 1.0
    )
    assert lr_warmup_cosine(10, 100, 10, 0.01) == 1.0 and lr_warmup_cosine(
        99, 100, 10, 0.01
    ) == pytest.approx(0.01)
    assert cosine_schedule(5, 1, 0.3, 1.0) == 0.3  # a 1-step run stays at the start value


def test_head_last_layer_is_weight_normalised():
    head = DinoHead(16, 32, 32, 8)
    with torch.no_grad():
        head.last_layer_v.mul_(7.0)  # the scale of v does not matter: W = v / ||v||
    x = torch.randn(3, 16)
    with torch.no_grad():
        out = head(x)
    assert out.shape == (3, 32) and float(out.abs().max()) <= 1.0 + 1e-5  # unit vectors . unit rows


def test_crops_have_the_declared_sizes_and_are_keyed():
    cfg = MultiCropConfig(global_size=32, local_size=16, n_local=3)
    x = torch.rand(5, 3, 40, 40)
    views = multi_crop(x, cfg, seed=0, step=3, ids=range(5))
    assert [tuple(v.shape) for v in views] == [(5, 3, 32, 32)] * 2 + [(5, 3, 16, 16)] * 3
    assert all(float(v.min()) >= 0 and float(v.max()) <= 1 for v in views)
    again = multi_crop(x, cfg, seed=0, step=3, ids=range(5))
    assert all(torch.equal(a, b) for a, b in zip(views, again, strict=True))
    other = multi_crop(x, cfg, seed=0, step=4, ids=range(5))
    assert not torch.equal(views[0], other[0])
    # sample b's crops depend on its key only, not on the rest of the batch
    alone = multi_crop(x[2:3], cfg, seed=0, step=3, ids=[2])
    assert all(torch.allclose(a[2:3], b, atol=1e-6) for a, b in zip(views, alone, strict=True))
    # the full-area crop is the identity, and its flip mirrors the image
    grid = resized_crop_grid(
        torch.tensor([[1.0, 0.5, 0.0, 0.0]] * 2), torch.tensor([False, True]), (1, 1), (1, 1), 40
    )
    y = torch.nn.functional.grid_sample(x[:2], grid, align_corners=False)
    assert torch.allclose(y[0], x[0], atol=1e-5) and torch.allclose(y[1], x[1].flip(-1), atol=1e-5)
    assert torch.allclose(hsv_to_rgb(rgb_to_hsv(x)), x, atol=1e-5)
    with pytest.raises(ValueError, match="local_scale"):
        MultiCropConfig(local_scale=(0.5, 0.2))


def test_two_step_run_exports_a_loadable_dinov2_folder(demos, tmp_path):
    from transformers import Dinov2Model

    from robot_dift.encoders import build_encoder
    from robot_dift.encoders.vit import ViTConfig

    out = pretrain_encoder([demos], tmp_path / "dino", progress=False, steps=2, **TINY)
    assert not (tmp_path / "dino.partial").exists()  # finished: checkpoints removed
    record = json.loads((out / "encoder.json").read_text())
    assert record["name"] == "dinov2" and record["config"]["input_size"] == 32
    report = json.loads((out / REPORT_FILE).read_text())
    assert report["train"]["steps"] == 2 and report["held_out"]["loss_curve"][0][0] == 0
    assert set(report["held_out"]["collapse"]) == {"trained", "random_init"}
    assert "no evidence of DINOv2" in report["note"] and report["wall_time_s"]["total"] > 0

    encoder = build_encoder(ViTConfig(name="dinov2", source=str(out), input_size=32))
    images = torch.rand(3, 3, 32, 32)
    with torch.no_grad():
        maps = encoder(images)
        again = build_encoder(ViTConfig(name="dinov2", source=str(out), input_size=32))(images)
    assert set(maps) == {"L0", "L1"}  # L2/L5/L8/L11 of 12 blocks, at the same relative depths of 2
    assert all(torch.equal(maps[k], again[k]) for k in maps)
    assert maps["L1"].shape == (3, 16, 4, 4)
    # ... and they are the exported model's own tokens, with the exported normalisation
    model = Dinov2Model.from_pretrained(str(out)).eval()
    pre = json.loads((out / "preprocessor_config.json").read_text())
    mean, std = (
        torch.tensor(pre["image_mean"]).view(1, 3, 1, 1),
        torch.tensor(pre["image_std"]).view(1, 3, 1, 1),
    )
    with torch.no_grad():
        hidden = model(pixel_values=(images - mean) / std, output_hidden_states=True).hidden_states[-1]
        tokens = model.layernorm(hidden)[:, 1:]  # (3, 16, C)
    assert torch.allclose(maps["L1"].flatten(2).transpose(1, 2), tokens, atol=1e-6)


def test_resume_equals_uninterrupted(demos, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    from robot_dift.teacher.dino import DinoObjective

    a = pretrain_encoder([demos], tmp_path / "a", progress=False, steps=4, keep_checkpoints=True, **TINY)
    original = DinoObjective.batch_loss

    def dies_at_step_2(self, images, step, ids):
        if step == 2:
            raise KeyboardInterrupt
        return original(self, images, step, ids)

    monkeypatch.setattr(DinoObjective, "batch_loss", dies_at_step_2)
    with pytest.raises(KeyboardInterrupt):
        pretrain_encoder([demos], tmp_path / "b", progress=False, steps=4, checkpoint_every_s=1e-9, **TINY)
    assert [p.name for p in checkpoint_dirs(tmp_path / "b.partial" / "dino")] == ["step_00000002"]
    monkeypatch.undo()
    b = pretrain_encoder([demos], tmp_path / "b", progress=False, steps=4, keep_checkpoints=True, **TINY)
    wa, wb = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    ra, rb = (json.loads((p / REPORT_FILE).read_text()) for p in (a, b))
    assert rb["train"]["resumed_from"] == 2 and ra["train"]["curve"] == rb["train"]["curve"]
    assert ra["held_out"]["loss_curve"] == rb["held_out"]["loss_curve"]
    # a resume with another architecture is refused, naming what differs
    with pytest.raises(ValueError, match="differs in: content"):
        pretrain_encoder(
            [demos], b, progress=False, steps=4, **{**TINY, "arch": {**TINY_ARCH, "hidden_size": 32}}
        )


def test_held_out_curve_every_n_steps_leaves_the_weights_bitwise_unchanged(demos, tmp_path):
    from safetensors.torch import load_file

    from robot_dift.teacher.report import HELD_OUT_PNG

    a = pretrain_encoder([demos], tmp_path / "a", progress=False, steps=3, **{**TINY, "eval_every": 1})
    b = pretrain_encoder([demos], tmp_path / "b", progress=False, steps=3, **{**TINY, "eval_every": 100})
    ha, hb = (json.loads((p / REPORT_FILE).read_text())["held_out"] for p in (a, b))
    assert [p[0] for p in ha["loss_curve"]] == [0, 1, 2, 3] and ha["every"] == 1
    assert [p[0] for p in hb["loss_curve"]] == [0, 3]  # the random start and the last step
    assert ha["loss_curve"][0] == hb["loss_curve"][0] and ha["loss_curve"][-1] == hb["loss_curve"][-1]
    assert all(math.isfinite(p[1]) for p in ha["loss_curve"])
    assert ha["loss_start"] == ha["loss_curve"][0][1] and ha["uniform_prediction_loss"] > 0  # the baselines
    wa, wb = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert (a / HELD_OUT_PNG).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_arguments_fail_clearly(demos, tmp_path, capsys):
    from robot_dift.cli import main

    with pytest.raises(ValueError, match="objective='mae'"):
        EncoderPretrainConfig(objective="mae")
    with pytest.raises(ValueError, match="multiple of the patch size"):
        EncoderPretrainConfig(image_size=36, dino=DinoConfig(crops=MultiCropConfig(global_size=36)))
    with pytest.raises(ValueError, match="steps or time_budget_s"):
        pretrain_encoder([demos], tmp_path / "x", **TINY)
    with pytest.raises(TypeError, match="did you mean 'batch_size'"):
        pretrain_encoder([demos], tmp_path / "x", batch_sise=3)
    assert (
        main(["pretrain-encoder", "--objective", "dino", "--data", str(demos), "--out", str(tmp_path / "o")])
        == 2
    )
    assert "--time-budget" in capsys.readouterr().err
    args = ["pretrain-encoder", "--objective", "dino", "--data", str(demos), "--out", str(tmp_path / "o")]
    assert main([*args, "--steps", "2", "--held-out-every", "-3"]) == 2
    assert capsys.readouterr().err == (
        "robot-dift pretrain-encoder: error: --held-out-every must be a positive number of steps, got -3\n"
    )
    with pytest.raises(SystemExit):
        main(["pretrain-encoder", "--objective", "mae", "--data", str(demos), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit):
        main(["pretrain-encoder", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "no evidence of SD2.1's semantics" in text and "none of DINOv2's" in text
