import copy
import math

import pytest
import torch

from robot_dift.backbone.student import StudentUNet
from robot_dift.backbone.teacher import TeacherUNet, noise_latents, sample_tau
from robot_dift.distill.alignment import alignment_loss, alignment_weight, cosine_alignment_terms
from robot_dift.distill.heads import ProjectionHeads
from robot_dift.distill.manifold import DistillConfig, ManifoldDistillation

MAPS = ("us3", "us6", "us8")


def _latents(n=2):
    g = torch.Generator().manual_seed(3)
    return torch.randn(n, 4, 16, 16, generator=g), torch.randn(n, 77, 64, generator=g)


def test_student_is_a_weight_copy_with_learned_timestep(tiny_components):
    student = StudentUNet(tiny_components.unet)
    assert student.timestep.item() == 261.0 and student.timestep.requires_grad
    for (k, a), (_, b) in zip(
        student.unet.state_dict().items(), tiny_components.unet.state_dict().items(), strict=False
    ):
        assert torch.equal(a, b), k
        assert a.data_ptr() != b.data_ptr()  # a copy, not shared storage
    assert StudentUNet(tiny_components.unet, timestep_init=100).timestep.item() == 100.0


def test_student_eval_is_bitwise_deterministic(tiny_components):
    student = StudentUNet(tiny_components.unet).eval()
    z0, text = _latents()
    with torch.no_grad():
        a, b = student(z0, text, MAPS), student(z0, text, MAPS)
    assert all(torch.equal(a[k], b[k]) for k in MAPS)


def test_teacher_frozen_and_untouched_by_student_training(tiny_components):
    distill = ManifoldDistillation.from_student(
        tiny_components.unet,
        tiny_components.scheduler,
        DistillConfig(maps=MAPS, head_cond_dim=32, head_blocks=1),
    )
    student = StudentUNet(tiny_components.unet)
    teacher = distill.teacher
    assert not any(p.requires_grad for p in teacher.parameters())
    distill.train()
    assert not teacher.training and not teacher.extractor.unet.training
    before = copy.deepcopy(teacher.state_dict())
    params = list(student.parameters()) + list(distill.trainable_parameters())
    assert all(p.requires_grad for p in student.parameters())
    opt = torch.optim.Adam(params, lr=1e-2)
    z0, text = _latents()
    loss, logs, tau = distill(z0, text, student(z0, text, MAPS))
    terms = {k.split("/")[1] for k in logs if k.startswith("align/")}
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())  # no gradient reaches the Teacher
    assert student.timestep.grad is not None and student.timestep.grad.abs() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in student.unet.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in distill.heads.parameters())
    opt.step()
    after = teacher.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert set(terms) == set(MAPS) and tau.shape == (2,)


def test_heads_are_identity_at_init(tiny_components):
    heads = ProjectionHeads({"us3": 64, "us8": 64, "us10": 32}, cond_dim=32, n_blocks=3)
    feats = {
        "us3": torch.randn(3, 64, 4, 4),
        "us8": torch.randn(3, 64, 8, 8),
        "us10": torch.randn(3, 32, 16, 16),
    }
    out = heads(feats, torch.tensor([1, 500, 999]))
    assert all(torch.equal(out[k], feats[k]) for k in feats)


def test_teacher_features_change_with_tau(tiny_components):
    teacher = TeacherUNet(tiny_components.unet, tiny_components.scheduler)
    z0, text = _latents(1)
    f_low, _ = teacher(z0, text, ("us6",), tau=torch.tensor([10]), generator=torch.Generator().manual_seed(0))
    f_high, _ = teacher(
        z0, text, ("us6",), tau=torch.tensor([900]), generator=torch.Generator().manual_seed(0)
    )
    assert not torch.allclose(f_low["us6"], f_high["us6"], atol=1e-4)


def test_noise_latents_matches_eq1(tiny_components):
    sched = tiny_components.scheduler
    z0 = torch.randn(2, 4, 8, 8)
    tau = torch.tensor([1, 999])
    z = noise_latents(sched, z0, tau, torch.Generator().manual_seed(5))
    eps = torch.randn(z0.shape, generator=torch.Generator().manual_seed(5))
    abar = sched.alphas_cumprod[tau].view(-1, 1, 1, 1)
    assert torch.allclose(z, abar.sqrt() * z0 + (1 - abar).sqrt() * eps, atol=1e-6)
    # SD2.1 schedule: scaled_linear 0.00085 .. 0.012 over 1000 steps
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000) ** 2
    assert torch.allclose(sched.alphas_cumprod, torch.cumprod(1 - betas, 0), atol=1e-6)


def test_sample_tau_range():
    tau = sample_tau(20000, generator=torch.Generator().manual_seed(0))
    assert tau.min() == 1 and tau.max() == 999 and tau.dtype == torch.int64
    with pytest.raises(ValueError):
        sample_tau(3, low=10, high=5)


def test_alignment_loss_hand_computed():
    # one map, N=1, C=2, 1x2 tokens: cos = 1 at the first token, 0 at the second -> term 0.5
    u = torch.tensor([[[[1.0, 0.0]], [[0.0, 2.0]]]])  # (1, 2, 1, 2): tokens (1,0) and (0,2)
    v = torch.tensor([[[[3.0, 5.0]], [[0.0, 0.0]]]])  # tokens (3,0) and (5,0)
    total, terms = alignment_loss({"us3": u}, {"us3": v})
    assert math.isclose(terms["us3"].item(), 0.5, abs_tol=1e-6)
    # second map with cos = -1 everywhere -> term 2; w_k weighting applies to the sum only
    total, terms = alignment_loss(
        {"us3": u, "us6": -v[:, :, :, :1] - 1}, {"us3": v, "us6": v[:, :, :, :1] + 1}, weights={"us6": 0.25}
    )
    assert math.isclose(terms["us6"].item(), 2.0, abs_tol=1e-6)
    assert math.isclose(total.item(), 0.5 + 0.25 * 2.0, abs_tol=1e-6)
    # scale invariance (l2 normalisation) and identical maps -> 0
    x = torch.randn(2, 8, 3, 3)
    assert cosine_alignment_terms({"a": 7 * x}, {"a": x})["a"].abs() < 1e-6
    with pytest.raises(ValueError, match="shape"):
        alignment_loss({"a": x}, {"a": x[:, :4]})
    with pytest.raises(KeyError):
        alignment_loss({"a": x}, {"a": x}, weights={"b": 1.0})


def test_lambda_schedule_eq4():
    T, l0, lmin = 1000, 0.1, 0.001
    t_decay = 500
    assert alignment_weight(0, T) == pytest.approx(l0)
    assert alignment_weight(t_decay // 2, T) == pytest.approx(lmin + (l0 - lmin) * 0.5)
    assert alignment_weight(t_decay, T) == pytest.approx(lmin)
    assert alignment_weight(T, T) == pytest.approx(lmin)
    assert alignment_weight(5 * T, T) == pytest.approx(lmin)  # constant after T_decay
    assert alignment_weight(250, 1001) == pytest.approx(lmin + (l0 - lmin) * 0.5)  # T_decay = floor(500.5)
    assert alignment_weight(123, T, mode="constant") == l0
    with pytest.raises(ValueError, match="mode"):
        alignment_weight(1, T, mode="cosine")


def test_distill_config_validation(tiny_components):
    with pytest.raises(ValueError, match="us12.*do not exist in the Teacher"):
        ManifoldDistillation.from_student(
            tiny_components.unet, tiny_components.scheduler, DistillConfig(maps=("us12",))
        )
    with pytest.raises(ValueError, match="non-empty and distinct"):
        DistillConfig(maps=("us3", "us3"))
    with pytest.raises(ValueError, match="lambda_mode"):
        DistillConfig(lambda_mode="linear")
