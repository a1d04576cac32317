"""CPU-scale stand-ins for the pretrained models the paper starts from, trained on simulator frames.

No pretrained weights can be downloaded on the machines this project is developed on, so the
`tiny` preset trains its own small models on MetaWorld frames, with the same code paths as the
paper's models:

    pretrain_teacher   `robot-dift pretrain-teacher`: a tiny latent diffusion model (diffusers
                       AutoencoderKL + text-conditioned UNet2DConditionModel, SD2.1's block types
                       and DDPM schedule), the stand-in for Stable Diffusion 2.1 (a diffusers folder)
    pretrain_encoder   `robot-dift pretrain-encoder --objective dino`: a small ViT trained by DINO
                       self-distillation, the stand-in for DINOv2 (a `dinov2` encoder folder)

They are no evidence of SD2.1's or DINOv2's semantics: they exist so that the comparison's
wiring and relative behaviour can be exercised on a CPU (docs/teacher.md).

    frames.py        FrameSet: dataset frames + random layouts, held-out split
    workdir.py       <out>.partial/: manifest, resume checks, time budget
    phase.py         one training phase on the step runner (keyed batches, curve)
    diffusion.py     the LDM recipe: TeacherConfig, VAE and denoising losses, both phases
    evaluate.py      held-out reconstruction / denoising loss, DDIM samples
    report.py        samples.png, held_out_curve.png, the report table
    pretrain.py      pretrain_teacher: the whole pipeline and the exported folder
    dino.py          the DINO objective (Caron et al. 2021): head, loss, centre, schedules
    crops.py         DINO's multi-crop augmentation on tensors
    encoder.py       pretrain_encoder: objectives registry, run, evaluation, export
    cli.py           `robot-dift pretrain-teacher` and `robot-dift pretrain-encoder`
"""

from robot_dift.teacher.diffusion import TeacherConfig
from robot_dift.teacher.pretrain import REPORT_FILE, SAMPLES_FILE, SOURCE_FILE, SOURCE_KIND, pretrain_teacher
from robot_dift.teacher.report import format_report

__all__ = [
    "REPORT_FILE",
    "SAMPLES_FILE",
    "SOURCE_FILE",
    "SOURCE_KIND",
    "TeacherConfig",
    "format_report",
    "pretrain_teacher",
]
