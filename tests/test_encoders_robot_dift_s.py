"""robot-dift-s: the BK-SDM-Small Student as a registry encoder, distilled from the full Teacher."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robot_dift.data.base import Episode
from robot_dift.data.hdf5 import write_robomimic_hdf5
from robot_dift.encoders import build_encoder, get_spec, load_encoder
from robot_dift.presets import resolve_train
from robot_dift.train.stages import train

RUN = {"run.steps": 1, "optim.batch_size": 2, "run.save_every": 1, "run.log_every": 1, "run.tracker": "none"}


@pytest.fixture(scope="module")
def small(tiny_folder):
    return build_encoder(get_spec("robot-dift-s").config("tiny", source=str(tiny_folder)))


def test_both_presets_emit_every_map_s2fpn_expects(small, tiny_folder):
    assert small.student.unet.mid_block is None
    images = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        maps = small(images, ["press the button"] * 2)
    full = build_encoder(get_spec("robot-dift").config("tiny", source=str(tiny_folder)))
    with torch.no_grad():
        ref = full(images, ["press the button"] * 2)
    assert set(maps) == {"us3", "us6", "us8"} and {k: v.shape for k, v in maps.items()} == {
        k: v.shape for k, v in ref.items()
    }
    # paper preset: the channels S2-FPN is built for, from the SD2.1 config (meta device, no weights)
    paper = get_spec("robot-dift-s").channels()
    assert (paper["us3"], paper["us6"], paper["us8"]) == (1280, 1280, 640) and "mid" not in paper
    assert sum(p.numel() for p in small.student.parameters()) < 0.65 * sum(
        p.numel() for p in full.student.parameters()
    )


def test_it_loads_the_teachers_weights_for_the_blocks_it_keeps(small):
    report = small.prune_report
    assert (
        report["not_loaded"] == []
        and report["from_teacher"]["up_blocks.2.attentions.1"] == "up_blocks.2.attentions.2"
    )
    s, t = small.student.unet.state_dict(), small.teacher_unet.state_dict()
    assert torch.equal(
        s["up_blocks.2.attentions.1.proj_out.weight"], t["up_blocks.2.attentions.2.proj_out.weight"]
    )
    assert "teacher_unet" not in dict(small.named_children())  # not in the encoder's weights


def test_stage1_distils_from_the_full_teacher_and_the_export_is_the_small_student(tiny_folder, tmp_path):
    rng = np.random.default_rng(0)
    data = tmp_path / "d.hdf5"
    eps = [
        Episode(
            actions=rng.uniform(-1, 1, (12, 4)).astype(np.float32),
            images={"corner": rng.integers(0, 256, (12, 32, 32, 3), dtype=np.uint8)},
            instruction="press the button",
            state=rng.normal(size=(12, 4)).astype(np.float32),
        )
    ]
    write_robomimic_hdf5(data, eps, env_args={"env_name": "synthetic", "type": "test", "env_kwargs": {}})
    cfg = resolve_train("stage1", "tiny", data=(str(data),), out=str(tmp_path / "s1"), encoder="robot-dift-s",
                        overrides=RUN)  # fmt: skip
    assert "mid" not in cfg.distill.maps and len(cfg.distill.maps) == 10
    summary = train(cfg, progress=False)
    assert summary["steps"] == 1
    export = tmp_path / "s1" / "backbone_ema"
    loaded = load_encoder(export)
    assert loaded.config.name == "robot-dift-s" and loaded.student.unet.mid_block is None
    assert loaded.teacher_unet is None  # an export carries the small Student only
    with pytest.raises(ValueError, match="build it from SD2.1 / the tiny teacher"):
        loaded.make_distiller(cfg.distill)
    with pytest.raises(ValueError, match="load it as encoder 'robot-dift-s'"):
        build_encoder(get_spec("robot-dift").config("tiny", source=str(export)))


def test_bad_student_value_fails_naming_it():
    with pytest.raises(ValueError, match="student='bk-tiny'; allowed: copy, bk-small"):
        get_spec("robot-dift-s").config("tiny", student="bk-tiny")


def test_student_cost_counts_macs_and_live_activation_bytes_by_hand():
    from robot_dift.bench.student_cost import LiveBytes, _macs, format_table, run

    a = torch.randn(64, 32)
    b = torch.randn(32, 16)
    assert _macs(lambda: a @ b) == 64 * 32 * 16  # one matmul: M N K multiply-accumulates
    with LiveBytes() as tracker:
        x = a * 2  # 64 x 32 floats = 8 KiB
        y = x @ b  # + 4 KiB while x is alive
        del x
        z = y + 1  # x freed: the peak stays 12 KiB
    assert tracker.peak == (64 * 32 + 64 * 16) * 4 and z.shape == (64, 16)
    report = run("tiny")
    ratios = report["robot_dift_s_over_robot_dift"]
    assert ratios["student_params"] < 0.65 and ratios["student_macs"] < 1.0
    assert "robot-dift-s" in format_table(report)
    # the meta device (how the paper widths are measured) gives the CPU run's figures: shapes decide them
    meta = run("tiny", ("robot-dift-s",), device="meta")["rows"][0]
    cpu = [r for r in report["rows"] if r["encoder"] == "robot-dift-s"][0]
    assert (
        meta["gmacs_per_frame"] == cpu["gmacs_per_frame"]
        and meta["student_params_m"] == cpu["student_params_m"]
    )
    assert meta["peak_activation_mb"] == cpu["peak_activation_mb"]
