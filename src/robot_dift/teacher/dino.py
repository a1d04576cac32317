"""DINO: self-distillation with no labels (Caron et al. 2021, "Emerging Properties in
Self-Supervised Vision Transformers", arXiv:2104.14294), at CPU scale.

A student g_s and a teacher g_t share one architecture: a ViT backbone (transformers
`Dinov2Model`, its CLS token) and a projection head (3-layer MLP -> L2-normalised bottleneck ->
weight-normalised last layer with K prototypes, `DinoHead`). For the views of an image (two global
crops x1, x2 and several local crops, `teacher.crops`):

    P_t(x) = softmax((g_t(x) - c) / tau_t)      teacher: centred and sharpened (Eq. 1; Sec. 3.1)
    P_s(x) = softmax(g_s(x) / tau_s)             student
    L = mean over pairs (x in {x1, x2}, x' any view, x' != x) of H(P_t(x), P_s(x'))   (Eq. 3),
        H(a, b) = -sum_k a_k log b_k
    c <- m c + (1 - m) mean_batch g_t(x1, x2)    centering, m = 0.9 (Eq. 4)
    theta_t <- lambda theta_t + (1 - lambda) theta_s   teacher = EMA of the student (Sec. 3.1)

with lambda following a cosine schedule from 0.996 to 1, tau_t a linear warmup from 0.04 to 0.07
over the first 30 % of training, tau_s = 0.1 (Sec. 4 / appendix; here tau_t defaults to 0.02, see
`DinoConfig`). The teacher gets no gradient
and runs in eval mode; the student is trained with AdamW (LR: linear warmup, then cosine to
`min_lr`), on the step runner, the teacher's update being the runner's EMA step.

Deliberate CPU-scale changes (all stated in docs/teacher.md): a sharper teacher (tau_t 0.02) and
milder crops (`cpu_crops`), measured to stay out of uniform collapse where the paper's values drift
into it within a few hundred steps on tabletop frames; weight decay is a constant
0.04 (DINO: cosine 0.04 -> 0.4), no drop-path, the last layer is not frozen during the first
epoch, a global gradient-norm clip of 3 (DINO clips each parameter's norm at 3).

Paper symbol -> code: g_s / g_t -> `DinoModel.student` / `.teacher`, c -> `DinoModel.center`,
tau_s / tau_t -> `student_temp` / `teacher_temperature(step)`, lambda -> `teacher_momentum(step)`,
K -> `DinoConfig.out_dim`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from robot_dift.config import Config
from robot_dift.teacher.crops import MultiCropConfig, multi_crop


def cpu_crops() -> MultiCropConfig:
    """Milder crops than DINO's for tabletop frames at 64 px (docs/teacher.md measured both)."""
    return MultiCropConfig(
        n_local=2, global_scale=(0.5, 1.0), local_scale=(0.25, 0.5), jitter_p=0.3, hue=0.0, gray_p=0.05,
        blur_p=(0.5, 0.1, 0.2), solarize_p=0.0,
    )  # fmt: skip


@dataclass(frozen=True)
class DinoConfig(Config):
    """The CPU-scale defaults differ from the paper's where docs/teacher.md measured the paper's values
    drift to uniform collapse here within the budget: the teacher temperature (paper 0.04 -> 0.07,
    here 0.02), and the crops (`cpu_crops`; the paper's are `MultiCropConfig()`)."""

    out_dim: int = 1024  # K prototypes (DINO: 65536)
    hidden_dim: int = 256  # head MLP width (DINO: 2048)
    bottleneck_dim: int = 64  # L2-normalised bottleneck (DINO: 256)
    norm_last_layer: bool = True  # the prototypes' norm fixed at 1 (DINO's default; False: a learned norm g)
    student_temp: float = 0.1
    teacher_temp: float = 0.02  # after the warmup (DINO: 0.04 -> 0.07)
    warmup_teacher_temp: float = 0.02
    warmup_teacher_temp_fraction: float = 0.3  # of the steps (DINO: 30 of 100 epochs)
    center_momentum: float = 0.9
    momentum_teacher: float = 0.996  # -> 1 with a cosine schedule
    crops: MultiCropConfig = field(default_factory=cpu_crops)

    def __post_init__(self):
        for name in ("out_dim", "hidden_dim", "bottleneck_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {name}={getattr(self, name)}")
        for name in ("student_temp", "teacher_temp", "warmup_teacher_temp"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {name}={getattr(self, name)}")
        if not 0 <= self.warmup_teacher_temp_fraction <= 1:
            raise ValueError(
                f"warmup_teacher_temp_fraction must lie in [0, 1], got {self.warmup_teacher_temp_fraction}"
            )
        for name in ("center_momentum", "momentum_teacher"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must lie in [0, 1], got {name}={getattr(self, name)}")


# -- schedules (pure functions of the step) -------------------------------------------------------


def cosine_schedule(step: int, steps: int, start: float, end: float) -> float:
    """start at step 0 -> end at step `steps` - 1, along half a cosine (DINO's `cosine_scheduler`)."""
    if steps <= 1:
        return start
    progress = min(max(step, 0), steps - 1) / (steps - 1)
    return end + 0.5 * (start - end) * (1 + math.cos(math.pi * progress))


def teacher_momentum(step: int, steps: int, base: float = 0.996) -> float:
    """lambda: the teacher's EMA momentum at update `step`, cosine from `base` to 1."""
    return cosine_schedule(step, steps, base, 1.0)


def teacher_temperature(step: int, steps: int, config: DinoConfig) -> float:
    """tau_t: linear from warmup_teacher_temp to teacher_temp over the warmup fraction, then constant."""
    warmup = int(round(config.warmup_teacher_temp_fraction * steps))
    start, end = config.warmup_teacher_temp, config.teacher_temp
    if step >= warmup:
        return end
    if warmup == 1:
        return start
    return start + (end - start) * step / (warmup - 1)  # np.linspace(start, end, warmup)[step]


def lr_warmup_cosine(step: int, steps: int, warmup_steps: int, min_ratio: float) -> float:
    """LR factor: linear warmup over `warmup_steps` (from 1/warmup), then cosine to `min_ratio`."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    return cosine_schedule(step - warmup_steps, steps - warmup_steps, 1.0, min_ratio)


# -- the loss ----------------------------------------------------------------------------------


def dino_loss(
    student_out: Sequence[torch.Tensor],
    teacher_out: Sequence[torch.Tensor],
    center: torch.Tensor,
    student_temp: float,
    teacher_temp: float,
) -> torch.Tensor:
    """Eq. 3: mean over (teacher view i, student view v != i) of E_batch H(P_t_i, P_s_v).

    student_out: one (B, K) logit tensor per view (the global views first, in the teacher's order);
    teacher_out: one (B, K) per global view; center (1, K). The teacher side gets no gradient."""
    log_p = [F.log_softmax(s.float() / student_temp, dim=-1) for s in student_out]
    total, pairs = 0.0, 0
    for i, t in enumerate(teacher_out):
        q = F.softmax((t.float() - center) / teacher_temp, dim=-1).detach()  # (B, K)
        for v, lp in enumerate(log_p):
            if v == i:
                continue
            total = total + torch.sum(-q * lp, dim=-1).mean()
            pairs += 1
    if pairs == 0:
        raise ValueError("the DINO loss needs at least one student view other than each teacher view")
    return total / pairs


@torch.no_grad()
def updated_center(
    center: torch.Tensor, teacher_out: Sequence[torch.Tensor], momentum: float
) -> torch.Tensor:
    """Eq. 4: c <- m c + (1 - m) mean of the teacher's outputs over every global view of the batch."""
    batch_center = torch.cat([t.float() for t in teacher_out]).mean(0, keepdim=True)  # (1, K)
    return center * momentum + batch_center * (1 - momentum)


# -- the model ---------------------------------------------------------------------------------


class DinoHead(nn.Module):
    """3-layer MLP (GELU) -> L2-normalised bottleneck -> weight-normalised linear layer to K
    prototypes, W_k = g_k v_k / ||v_k||, with g_k fixed at 1 (DINO's `norm_last_layer=True`) or learned."""

    def __init__(
        self, in_dim: int, out_dim: int, hidden_dim: int, bottleneck_dim: int, norm_last_layer: bool = True
    ):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, bottleneck_dim),
        )
        for m in self.mlp:
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
        self.last_layer_v = nn.Parameter(
            nn.Linear(bottleneck_dim, out_dim, bias=False).weight.detach().clone()
        )
        self.last_layer_g = nn.Parameter(torch.ones(out_dim, 1), requires_grad=not norm_last_layer)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.normalize(self.mlp(x), dim=-1)  # (B, bottleneck)
        return F.linear(x, self.last_layer_g * F.normalize(self.last_layer_v, dim=1))  # (B, K)


class DinoNetwork(nn.Module):
    """Backbone CLS token -> head."""

    def __init__(self, backbone: nn.Module, head: DinoHead):
        super().__init__()
        self.backbone, self.head = backbone, head

    def features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.backbone(pixel_values=pixel_values).pooler_output  # (B, C): the CLS token after the norm

    def forward(self, views: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """Views of equal size are batched through the backbone together (as DINO does)."""
        out, i = [], 0
        while i < len(views):
            j = i
            while j < len(views) and views[j].shape == views[i].shape:
                j += 1
            logits = self.head(self.features(torch.cat(list(views[i:j]))))
            out.extend(logits.chunk(j - i))
            i = j
        return out


class DinoModel(nn.Module):
    """Student (trained), teacher (EMA of the student, no gradient, eval mode) and the centre c."""

    def __init__(self, backbone: nn.Module, embed_dim: int, config: DinoConfig):
        super().__init__()
        head = DinoHead(
            embed_dim, config.out_dim, config.hidden_dim, config.bottleneck_dim, config.norm_last_layer
        )
        self.student = DinoNetwork(backbone, head)
        self.teacher = copy.deepcopy(self.student).requires_grad_(False).eval()  # theta_t <- theta_s
        self.register_buffer("center", torch.zeros(1, config.out_dim))
        self.config = config

    def train(self, mode: bool = True):
        super().train(mode)
        self.teacher.eval()  # the teacher never trains
        return self

    def loss(self, views: Sequence[torch.Tensor], teacher_temp: float, update_center: bool = True):
        """The DINO loss of one batch's views ([global 1, global 2, locals...]), updating c when asked.

        Returns (loss, teacher logits of the global views)."""
        with torch.no_grad():
            teacher_out = self.teacher(views[:2])
        student_out = self.student(views)
        loss = dino_loss(student_out, teacher_out, self.center, self.config.student_temp, teacher_temp)
        if update_center:
            self.center.copy_(updated_center(self.center, teacher_out, self.config.center_momentum))
        return loss, teacher_out


class TeacherEMA:
    """The runner's EMA hook for DINO: after every applied optimiser step, theta_t <- lambda theta_t +
    (1 - lambda) theta_s over every parameter pair of the two networks, lambda =
    teacher_momentum(updates so far, steps). Its state (the update count) is checkpointed by the
    runner; the teacher's weights are in the model's state."""

    def __init__(self, teacher: nn.Module, student: nn.Module, steps: int, base_momentum: float):
        self.pairs = list(zip(teacher.parameters(), student.parameters(), strict=True))
        self.steps, self.base = steps, base_momentum
        self.updates = 0

    @torch.no_grad()
    def step(self, trained_params: Sequence[torch.Tensor]) -> None:
        """`trained_params` (the runner's list) must be the student's trainable parameters."""
        student = {id(s) for _, s in self.pairs}
        if not all(id(p) in student for p in trained_params):
            raise ValueError("TeacherEMA.step got parameters that are not the student's")
        m = teacher_momentum(self.updates, self.steps, self.base)
        for t, s in self.pairs:
            t.mul_(m).add_(s.detach(), alpha=1 - m)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])


# -- the objective, as `teacher.encoder` drives it ------------------------------------------------

STREAM_HELD_OUT = 10_000  # key offset of the held-out views (never a training view's key)


class DinoObjective:
    """DINO bound to one run: the model the runner trains, its EMA hook, the batch loss and the
    held-out loss. Images come in as (B, 3, S, S) float [0, 1]; `normalize` maps a view to the
    backbone's input (the exported preprocessor's mean/std)."""

    name = "dino"

    def __init__(self, backbone: nn.Module, config: DinoConfig, steps: int, seed: int, normalize):
        self.config, self.steps, self.seed, self.normalize = config, steps, seed, normalize
        self.model = DinoModel(backbone, int(backbone.config.hidden_size), config)
        self.ema = TeacherEMA(self.model.teacher, self.model.student, steps, config.momentum_teacher)

    def views(self, images: torch.Tensor, seed: int, step: int, ids: Sequence[int]) -> list[torch.Tensor]:
        return [self.normalize(v) for v in multi_crop(images, self.config.crops, seed, step, ids)]

    def batch_loss(self, images: torch.Tensor, step: int, ids: Sequence[int]) -> tuple[torch.Tensor, dict]:
        """The training loss of step `step` (updates the centre); logs the schedules and the
        teacher's entropies (collapse: H(P_t) -> 0 with H(mean P_t) -> 0, or H(P_t) -> log K)."""
        temp = teacher_temperature(step, self.steps, self.config)
        loss, teacher_out = self.model.loss(self.views(images, self.seed, step, ids), temp)
        with torch.no_grad():
            ent, ent_mean = teacher_entropies(teacher_out, self.model.center, temp)
        return loss, {
            "loss/total": loss.detach(),
            "teacher_temp": temp,
            "momentum": teacher_momentum(self.ema.updates, self.steps, self.config.momentum_teacher),
            "teacher_entropy": ent,
            "teacher_mean_entropy": ent_mean,
        }

    @torch.no_grad()
    def held_out_loss(self, images: torch.Tensor, batch_size: int = 64) -> float:
        """The DINO loss on fixed views of held-out images (keyed, the same at every call), at the final
        teacher temperature and the current centre (not updated)."""
        total = 0.0
        for i in range(0, len(images), batch_size):
            chunk = images[i : i + batch_size]
            ids = range(i, i + len(chunk))
            loss, _ = self.model.loss(
                self.views(chunk, self.seed + STREAM_HELD_OUT, 0, ids),
                self.config.teacher_temp,
                update_center=False,
            )
            total += float(loss) * len(chunk)
        return total / len(images)

    def export_backbone(self) -> nn.Module:
        """The teacher's backbone (DINO evaluates and ships the teacher)."""
        return self.model.teacher.backbone

    def image_forwards_per_step(self, batch_size: int) -> float:
        """A training step's cost in 64 px single-image forwards (backward ~ 2 forwards), for budgets."""
        c = self.config.crops
        student = 2 + c.n_local * (c.local_size / c.global_size) ** 2
        return batch_size * (3 * student + 2)


def teacher_entropies(
    teacher_out: Sequence[torch.Tensor], center: torch.Tensor, temp: float
) -> tuple[float, float]:
    """Mean per-sample entropy H(P_t) and the entropy of the batch-mean distribution H(mean P_t), nats."""
    p = torch.cat([F.softmax((t.float() - center) / temp, dim=-1) for t in teacher_out])  # (n, K)
    ent = float(-(p * p.clamp(min=1e-12).log()).sum(-1).mean())
    mean = p.mean(0)
    return ent, float(-(mean * mean.clamp(min=1e-12).log()).sum())
