import pytest
import torch

from robot_dift.policy.ema import ema_decay, make_ema
from robot_dift.policy.head import DiffusionActionHead, HeadConfig
from robot_dift.policy.unet1d import ConditionalUnet1D


def _head(**kw):
    return DiffusionActionHead(
        HeadConfig(down_dims=(16, 32, 64), step_embed_dim=16, **kw),
        action_dim=4,
        horizon=16,
        global_cond_dim=10,
    )


def test_unet1d_shapes_paper_widths():
    net = ConditionalUnet1D(7, global_cond_dim=1024, step_embed_dim=128, down_dims=(256, 512, 1024))
    out = net(torch.randn(2, 16, 7), torch.tensor([3, 50]), torch.randn(2, 1024))
    assert out.shape == (2, 16, 7)


def test_ddim_sampling_shapes_and_seed():
    head = _head(num_inference_steps=8).eval()
    cond = torch.randn(3, 10)
    a = head.sample(cond, torch.Generator().manual_seed(0))
    b = head.sample(cond, torch.Generator().manual_seed(0))
    assert a.shape == (3, 16, 4) and torch.equal(a, b)
    assert a.abs().max() <= 1.0 + 1e-6  # clip_sample keeps x0 in [-1, 1]
    assert head.scheduler.config.beta_schedule == "squaredcos_cap_v2"
    assert head.scheduler.config.num_train_timesteps == 100
    assert head.scheduler.config.prediction_type == "epsilon"


def test_loss_and_padding_mask():
    head = _head(mask_padding_loss=True)
    cond, actions = torch.randn(2, 10), torch.rand(2, 16, 4) * 2 - 1
    pad = torch.zeros(2, 16, dtype=torch.bool)
    pad[:, 10:] = True
    loss = head.loss(cond, actions, pad, torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert head.unet.final_conv[1].weight.grad is not None


def test_noise_samples_per_obs_repeats_the_encoding():
    head = _head(noise_samples_per_obs=4)
    seen = []
    h = head.unet.register_forward_hook(lambda m, i, o: seen.append(i[2].shape))
    head.loss(torch.randn(2, 10), torch.zeros(2, 16, 4))
    h.remove()
    assert seen == [torch.Size([8, 10])]


def test_head_config_validation():
    with pytest.raises(ValueError, match="num_inference_steps"):
        HeadConfig(num_inference_steps=0)
    with pytest.raises(ValueError, match="horizon"):
        DiffusionActionHead(HeadConfig(), action_dim=4, horizon=10, global_cond_dim=8)


def test_ema_decay_formula_and_diffusers_agree():
    for step, expected in [(0, 0.0), (1, 0.0), (2, 1 - 2**-0.75), (11, 1 - 11**-0.75), (10**7, 0.9999)]:
        assert ema_decay(step) == pytest.approx(expected)
    ema = make_ema([torch.nn.Parameter(torch.zeros(3))])
    for step in (1, 2, 5, 100, 12345):
        assert ema.get_decay(step) == pytest.approx(ema_decay(step))


def test_ema_copies_frozen_parameters():
    trainable, frozen = (
        torch.nn.Parameter(torch.zeros(2)),
        torch.nn.Parameter(torch.zeros(2), requires_grad=False),
    )
    ema = make_ema([trainable, frozen])
    with torch.no_grad():
        trainable.fill_(1.0)
        frozen.fill_(1.0)
    ema.step([trainable, frozen])  # optimisation_step 1 -> decay 0: full copy
    ema.step([trainable, frozen])
    with torch.no_grad():
        trainable.fill_(3.0)
        frozen.fill_(3.0)
    ema.step([trainable, frozen])  # step 3: decay 1 - 3^-0.75 averaging; frozen copied
    d = ema_decay(3)
    assert torch.allclose(ema.shadow_params[0], torch.full((2,), d * 1.0 + (1 - d) * 3.0))
    assert torch.equal(ema.shadow_params[1], torch.full((2,), 3.0))
