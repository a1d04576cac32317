"""The BK-SDM-Small Student: its layout, the maps S2-FPN and the alignment read, Teacher weights."""

from __future__ import annotations

import pytest
import torch

from robot_dift.backbone.prune import prune_unet, pruned_config
from robot_dift.backbone.sd import build_tiny_components
from robot_dift.backbone.unet_maps import UNetFeatureExtractor
from robot_dift.constants import DEFAULT_FPN_MAPS, UNET_MAP_NAMES


@pytest.fixture(scope="module")
def teacher():
    return build_tiny_components(0).unet.eval()


def test_layout_one_layer_per_down_stage_two_per_up_stage_no_mid(teacher):
    student, report = prune_unet(teacher)
    assert student.mid_block is None and student.config.layers_per_block == 1
    assert [len(b.resnets) for b in student.down_blocks] == [1, 1, 1, 1]
    assert [len(b.resnets) for b in student.up_blocks] == [2, 2, 2, 2]
    assert report["student_params"] < 0.65 * report["teacher_params"]


def test_every_map_but_mid_at_the_teachers_shape(teacher):
    student, _ = prune_unet(teacher)
    ft, fs = UNetFeatureExtractor(teacher), UNetFeatureExtractor(student)
    assert fs.available_maps == tuple(m for m in UNET_MAP_NAMES if m != "mid")
    assert set(DEFAULT_FPN_MAPS) <= set(fs.available_maps)  # what S2-FPN reads
    x, emb = torch.randn(2, 4, 16, 16), torch.randn(2, 77, 64)
    with torch.no_grad():
        mt, ms = ft(x, 261.0, emb, fs.available_maps), fs(x, 261.0, emb, fs.available_maps)
    assert {k: v.shape for k, v in ms.items()} == {k: v.shape for k, v in mt.items()}
    assert fs.map_channels() == {k: v for k, v in ft.map_channels().items() if k != "mid"}
    with pytest.raises(ValueError, match=r"map\(s\) \['mid'\] do not exist"):
        fs(x, 261.0, emb, ["mid"])


def test_kept_blocks_load_the_teachers_weights(teacher):
    student, report = prune_unet(teacher)
    assert report["not_loaded"] == []
    f = report["from_teacher"]
    assert f["down_blocks.0.resnets.0"] == "down_blocks.0.resnets.0"
    assert f["up_blocks.1.resnets.0"] == "up_blocks.1.resnets.0"
    assert f["up_blocks.1.resnets.1"] == "up_blocks.1.resnets.2"  # the skip from the stage's input side
    assert f["up_blocks.2.attentions.1"] == "up_blocks.2.attentions.2"
    assert not any(k.startswith("mid_block") for k in f.values())
    s, t = student.state_dict(), teacher.state_dict()
    assert torch.equal(s["up_blocks.1.resnets.1.conv1.weight"], t["up_blocks.1.resnets.2.conv1.weight"])
    assert torch.equal(
        s["down_blocks.2.attentions.0.proj_in.weight"], t["down_blocks.2.attentions.0.proj_in.weight"]
    )
    assert torch.equal(s["time_embedding.linear_1.weight"], t["time_embedding.linear_1.weight"])


def test_bad_recipe_and_layout_fail_clearly(teacher):
    with pytest.raises(ValueError, match="recipe='bk-tiny'; allowed: bk-small"):
        pruned_config(teacher.config, "bk-tiny")
    with pytest.raises(ValueError, match="layers_per_block=1"):
        pruned_config({**teacher.config, "layers_per_block": 1})
