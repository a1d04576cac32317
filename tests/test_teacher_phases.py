"""The tiny teacher's phases on the step runner: keyed batches, so an interrupted phase resumes to exactly
the uninterrupted result (weights, optimiser, EMA, loss curve) without saving generator state."""

import math

import pytest
import torch

from robot_dift.backbone.sd import build_tiny_components
from robot_dift.policy.ema import make_ema
from robot_dift.teacher.diffusion import TeacherConfig, train_unet, train_vae
from robot_dift.train.runner import checkpoint_dirs

CONFIG = TeacherConfig(
    image_size=32, vae_batch_size=4, unet_batch_size=4, warmup_steps=2, checkpoint_every_s=3600.0
)


def _frames(n: int = 12) -> torch.Tensor:
    return torch.randint(
        0, 256, (n, 3, 32, 32), generator=torch.Generator().manual_seed(0), dtype=torch.uint8
    )


def _components():
    return build_tiny_components(0, unet_config={"sample_size": 8}, vae_config={"sample_size": 32})


class Crash(Exception):
    pass


def _crash_on_call(module: torch.nn.Module, name: str, call: int) -> None:
    """Make module.<name> raise on its `call`-th call (1-based)."""
    original, count = getattr(module, name), [0]

    def wrapped(*args, **kwargs):
        count[0] += 1
        if count[0] == call:
            raise Crash
        return original(*args, **kwargs)

    setattr(module, name, wrapped)


def _states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_vae_phase_resume_equals_uninterrupted(tmp_path):
    frames, config = _frames(), CONFIG.replace(vae_steps=4)
    vae_a = _components().vae
    a = train_vae(vae_a, frames, config, tmp_path / "a", None, progress=False)
    assert a.steps == 4 and a.stopped_by == "steps" and len(a.rows) == 4

    vae_b = _components().vae
    _crash_on_call(vae_b, "encode", 3)  # dies in step 2, after step 1's checkpoint
    with pytest.raises(Crash):
        train_vae(
            vae_b, frames, config.replace(checkpoint_every_s=1e-9), tmp_path / "b", None, progress=False
        )
    assert [p.name for p in checkpoint_dirs(tmp_path / "b")] == ["step_00000002"]
    vae_b = _components().vae  # a fresh process: the same seeded start, weights from the checkpoint
    b = train_vae(vae_b, frames, config, tmp_path / "b", None, progress=False)
    assert b.resumed_from == 2 and b.steps == 4
    assert _states_equal(vae_a.state_dict(), vae_b.state_dict())  # bitwise
    assert [r["mse"] for r in a.rows] == [r["mse"] for r in b.rows]  # the curve spans both runs


def test_unet_phase_with_ema_resumes_to_more_steps(tmp_path):
    comps = _components()
    latents = torch.randn(10, 4, 8, 8, generator=torch.Generator().manual_seed(1))
    caption_ids = torch.tensor([0, 1] * 5)
    text_emb = torch.randn(2, 77, 64, generator=torch.Generator().manual_seed(2))
    empty = torch.zeros(1, 77, 64)

    def run(steps, out, fresh=True):
        c = _components() if fresh else comps
        ema = make_ema(c.unet.parameters())
        r = train_unet(
            c.unet, c.scheduler, latents, caption_ids, text_emb, empty, CONFIG.replace(unet_steps=steps),
            out, None, False, ema, {"vae_step": 0},
        )  # fmt: skip
        return r, c.unet, ema

    a, unet_a, ema_a = run(4, tmp_path / "a")
    run(2, tmp_path / "b")
    b, unet_b, ema_b = run(4, tmp_path / "b")  # asks for more steps: trains on from step 2
    assert b.resumed_from == 2 and b.steps == 4
    assert _states_equal(unet_a.state_dict(), unet_b.state_dict())
    assert all(torch.equal(x, y) for x, y in zip(ema_a.shadow_params, ema_b.shadow_params, strict=True))
    assert ema_a.optimization_step == ema_b.optimization_step == 4
    # a checkpoint of a U-Net trained on other latents (another VAE step) is refused
    with pytest.raises(ValueError, match="other inputs"):
        c = _components()
        train_unet(
            c.unet, c.scheduler, latents, caption_ids, text_emb, empty, CONFIG.replace(unet_steps=6),
            tmp_path / "b", None, False, make_ema(c.unet.parameters()), {"vae_step": 7},
        )  # fmt: skip


def test_time_budget_stops_a_phase_and_the_bar_counts_steps(tmp_path, capsys):
    vae = _components().vae
    r = train_vae(vae, _frames(), CONFIG.replace(vae_steps=10_000), tmp_path / "v", 1.0, progress=True)
    assert r.stopped_by == "time_budget" and 1 <= r.steps < 10_000 and len(r.rows) == r.steps
    err = capsys.readouterr().err
    # the bar counts steps (of the 10000 asked for); the budget's seconds go in its postfix
    assert "/10000 [" in err and "budget=1/1s" in err and "step=1/10000" not in err


def test_held_out_curve_spans_a_resume_and_leaves_the_weights_alone(tmp_path):
    from robot_dift.teacher.evaluate import held_out_recon_mse
    from robot_dift.teacher.phase import HeldOut

    frames, config = _frames(), CONFIG.replace(vae_steps=5)
    held_out_frames = _frames(4) // 2 + 60  # other pixels than the training frames

    def held_out(vae):
        return HeldOut(lambda: {"recon_mse": held_out_recon_mse(vae, held_out_frames, "fp32")}, every=2)

    plain = _components().vae
    train_vae(plain, frames, config, tmp_path / "plain", None, progress=False)
    vae_a = _components().vae
    a = train_vae(vae_a, frames, config, tmp_path / "a", None, False, held_out(vae_a))
    assert [p[0] for p in a.held_out_curve(["recon_mse"])] == [0, 2, 4, 5]  # every 2 from 0, the last
    assert all(math.isfinite(p[1]) for p in a.held_out_curve(["recon_mse"]))
    assert _states_equal(plain.state_dict(), vae_a.state_dict())  # bitwise: the evaluation changed nothing

    vae_b = _components().vae
    # calls: step 0's evaluation, steps 0 and 1, step 2's evaluation, step 2; dies in step 3, so the
    # resumed run starts from the checkpoint after 3 steps, with the points of steps 0 and 2 logged
    _crash_on_call(vae_b, "encode", 6)
    with pytest.raises(Crash):
        train_vae(
            vae_b, frames, config.replace(checkpoint_every_s=1e-9), tmp_path / "b", None, False,
            held_out(vae_b),
        )  # fmt: skip
    vae_b = _components().vae
    b = train_vae(vae_b, frames, config, tmp_path / "b", None, False, held_out(vae_b))
    assert b.resumed_from == 3 and _states_equal(vae_a.state_dict(), vae_b.state_dict())
    assert b.held_out_curve(["recon_mse"]) == a.held_out_curve(["recon_mse"])  # across the resume
    with pytest.raises(ValueError, match="every=0"):
        HeldOut(lambda: {}, every=0)
