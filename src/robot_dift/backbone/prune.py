"""A smaller Student U-Net by block removal (BK-SDM, Kim et al. 2023), initialised from the Teacher.

Manifold Distillation does not need the Student to copy the Teacher's architecture: it needs the
named maps the alignment and S2-FPN read, at the Teacher's channels and resolutions. BK-SDM-Small's
recipe, applied to the SD U-Net:

- every down stage keeps one (resnet, attention) pair of its two, plus its downsampler;
- every up stage keeps two of its three pairs, plus its upsampler;
- the mid block is removed (BK-SDM-Base and -Small both drop it), so there is no `mid` map.

Widths, stages, the time embedding, conv_in and conv_out are unchanged, so the decoder taps keep the
paper's numbering (docs/facts.md section 1: layer j of up block i is us(3i + j + 1), slot 3i + 3 the
upsampler) and every map us1 .. us10 exists at the Teacher's shape. Kept blocks load the Teacher's
weights: down layer 0 <- Teacher down layer 0; up layer 0 <- Teacher up layer 0 and up layer 1 <-
Teacher up layer 2, the one whose skip input has the same width (the last layer of an up stage reads
the skip from the stage's input side). `init_report` lists every Student module and where it came from.

    student_unet, report = prune_unet(teacher_unet)        # BK-SDM-Small layout, Teacher weights
    report["from_teacher"]["up_blocks.1.resnets.1"]        # "up_blocks.1.resnets.2"
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from diffusers import UNet2DConditionModel

PruneRecipe = Literal["bk-small"]
PRUNE_RECIPES: tuple[str, ...] = ("bk-small",)
# layer of the Teacher each kept Student layer starts from, per stage side (see the module docstring)
_DOWN_FROM = {0: 0}
_UP_FROM = {0: 0, 1: 2}


def pruned_config(config: dict[str, Any], recipe: str = "bk-small") -> dict[str, Any]:
    """The Student's diffusers config: the Teacher's with one layer per block and no mid block."""
    if recipe not in PRUNE_RECIPES:
        raise ValueError(f"recipe={recipe!r}; allowed: {', '.join(PRUNE_RECIPES)}")
    if int(config.get("layers_per_block", 2)) != 2:
        raise ValueError(
            f"bk-small prunes an SD U-Net with layers_per_block=2; got layers_per_block={config.get('layers_per_block')}"
        )
    out = {k: v for k, v in dict(config).items() if not k.startswith("_")}
    out.update(layers_per_block=1, mid_block_type=None)
    return out


def is_pruned(unet: UNet2DConditionModel) -> bool:
    """Whether `unet` has the bk-small layout (one layer per block, no mid block)."""
    return unet.mid_block is None and int(unet.config.layers_per_block) == 1


def _student_to_teacher(name: str) -> str | None:
    """The Teacher parameter a Student parameter starts from (None: no counterpart)."""
    parts = name.split(".")
    if parts[0] == "mid_block":
        return None  # removed: cannot occur
    if parts[0] in ("down_blocks", "up_blocks") and len(parts) > 3 and parts[2] in ("resnets", "attentions"):
        table = _DOWN_FROM if parts[0] == "down_blocks" else _UP_FROM
        parts[3] = str(table[int(parts[3])])
    return ".".join(parts)


def _module_of(name: str) -> str:
    """The block a parameter belongs to, e.g. up_blocks.1.resnets.1 (conv_in, time_embedding ...)."""
    parts = name.split(".")
    if parts[0] in ("down_blocks", "up_blocks") and len(parts) > 3:
        return ".".join(parts[:4])
    return parts[0]


@torch.no_grad()
def prune_unet(
    teacher: UNet2DConditionModel, recipe: str = "bk-small"
) -> tuple[UNet2DConditionModel, dict[str, Any]]:
    """A BK-SDM-Small Student built from `teacher`'s config, each kept block with the Teacher's weights.

    Returns (student, report): report["from_teacher"] maps every Student block to the Teacher block it
    was copied from; report["not_loaded"] lists Student parameters without a same-shaped Teacher
    counterpart (empty for the SD U-Net layouts); parameter counts of both."""
    student = UNet2DConditionModel.from_config(pruned_config(teacher.config, recipe))
    dtype = next(teacher.parameters()).dtype
    if dtype != torch.float32:
        student = student.to(dtype=dtype)
    source = teacher.state_dict()
    state, from_teacher, not_loaded = {}, {}, []
    for name, tensor in student.state_dict().items():
        origin = _student_to_teacher(name)
        if origin is not None and origin in source and source[origin].shape == tensor.shape:
            state[name] = source[origin].clone()
            from_teacher[_module_of(name)] = _module_of(origin)
        else:
            state[name] = tensor
            not_loaded.append(name)
    student.load_state_dict(state)
    report = {
        "recipe": recipe,
        "from_teacher": from_teacher,
        "not_loaded": not_loaded,
        "teacher_params": sum(p.numel() for p in teacher.parameters()),
        "student_params": sum(p.numel() for p in student.parameters()),
    }
    return student, report
