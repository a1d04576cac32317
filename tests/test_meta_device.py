"""Device-correctness on a CPU-only machine: run the training steps and inference on the `meta` device.

Mixing a meta tensor with a (non-scalar) CPU tensor raises, also inside nn.Linear (docs/facts.md section
8), so any tensor that a step creates on the CPU and forgets to move - the bug that made Stage I fail
on CUDA (tau drawn on the CPU reaching the Teacher's time embedding and the heads' Fourier features)
- fails these tests exactly as it would fail on a GPU. Meta tensors carry no data, so the tests cost
only graph construction.
"""

import pytest
import torch
from helpers import tiny_obs, tiny_policy, tiny_policy_config

from robot_dift.constants import ACTION, ACTION_IS_PAD, OBS_IS_PAD, OBS_STATE
from robot_dift.encoders import ENCODERS
from robot_dift.presets import get_preset
from robot_dift.train.config import DataConfig, TrainConfig
from robot_dift.train.runner import RunConfig
from robot_dift.train.stages import TrainModule

META = torch.device("meta")


def _batch(use_state: bool = False) -> dict:
    obs = tiny_obs(2)
    batch = {
        **obs,
        ACTION: torch.randn(2, 16, 4),
        ACTION_IS_PAD: torch.zeros(2, 16, dtype=torch.bool),
        OBS_IS_PAD: torch.zeros(2, 2, dtype=torch.bool),
    }
    if use_state:
        batch[OBS_STATE] = torch.randn(2, 2, 3)
    return {k: v.to(META) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _module(stage: str, encoder: str, **policy_fields) -> TrainModule:
    policy_cfg = tiny_policy_config(
        encoder, "native" if encoder == "resnet18-gn" else "s2fpn", **policy_fields
    )
    distill = None
    if stage == "stage1":
        maps = ("us3", "us6", "us8") if encoder == "robot-dift" else ("L2", "L11")
        distill = get_preset("tiny").distill.replace(maps=maps)
    cfg = TrainConfig(
        stage=stage,
        policy=policy_cfg,
        distill=distill,
        data=DataConfig(paths=("unused.hdf5",)),
        run=RunConfig(out="unused", steps=10),
    )
    from robot_dift.policy.policy import RobotDiftPolicy

    policy = RobotDiftPolicy(cfg.policy)
    distiller = policy.encoder.make_distiller(cfg.distill) if distill is not None else None
    return TrainModule(policy, distiller, cfg).to(META)


@pytest.mark.parametrize("encoder", ["robot-dift", "robot-dino"])
def test_stage1_step_on_meta(encoder):
    module = _module("stage1", encoder, use_state=True, state_dim=3)
    loss, logs = module(_batch(use_state=True), step=3, sample_ids=[4, 5])
    assert loss.device == META and logs["loss/align"].device == META
    loss.backward()
    assert any(p.grad is not None for p in module.policy.encoder.parameters())  # the encoder trains
    assert all(p.grad is None for p in module.distiller.teacher.parameters())  # the Teacher does not


@pytest.mark.parametrize("encoder", sorted(ENCODERS))
def test_stage2_step_and_inference_on_meta(encoder, monkeypatch):
    if ENCODERS[encoder].requires:  # VGGT / FastVGGT: the adapter's code path on stand-in aggregators
        from test_encoders_vggt import FakeAggregator, FakeFastAggregator, _install

        _install(monkeypatch, FakeFastAggregator if encoder == "fastvggt" else FakeAggregator)
    freeze = ENCODERS[encoder].stage2 == "frozen"
    state = bool(ENCODERS[encoder].state_obs)  # oracle-state: the objects reach the policy as state
    fields = {"use_state": True, "state_dim": 3} if state else {}
    module = _module("stage2", encoder, freeze_encoder=freeze, **fields)
    loss, _ = module(_batch(use_state=state), step=0, sample_ids=[0, 1])
    assert loss.device == META
    loss.backward()
    policy = module.policy.eval()
    chunk = policy.predict_action_chunk(_batch(use_state=state))
    assert chunk.shape == (2, 8, 4) and chunk.device == META


# what mixing a CPU tensor into a meta computation raises (torch's own message, either way round)
_CPU_ON_META = r"Tensor on device (cpu|meta) is not on the expected device (meta|cpu)"


def _owner_forgets_the_device(monkeypatch):
    """Break the one owner of the device rule: the step's draws (tau, eps, the policy's noise and
    diffusion step) are made on the CPU and never moved to the model's device."""
    from robot_dift.train import stages

    class CpuRandom(stages.KeyedRandom):
        def __init__(self, seed, step, ids, device="cpu"):
            super().__init__(seed, step, ids, "cpu")  # forgets `device`

    monkeypatch.setattr(stages, "KeyedRandom", CpuRandom)


@pytest.mark.parametrize("stage,encoder", [("stage1", "robot-dift"), ("stage2", "resnet18-gn")])
def test_a_forgotten_cpu_tensor_fails_on_meta(stage, encoder, monkeypatch):
    """The tests above can fail: with the owner broken, a tensor made on the CPU reaches the step
    (no layer below moves it back), and torch reports the CPU tensor in a meta computation."""
    _owner_forgets_the_device(monkeypatch)
    module = _module(stage, encoder, freeze_encoder=stage == "stage2" and encoder != "resnet18-gn")
    with pytest.raises(RuntimeError, match=_CPU_ON_META):
        module(_batch(), step=0, sample_ids=[0, 1])


def test_tau_made_on_the_cpu_fails_in_the_alignment(monkeypatch):
    """Only tau forgotten (the original CUDA bug): the Teacher and the heads do not rescue it."""
    from robot_dift import rng

    real = rng.KeyedRandom.randint
    drawn = []

    def cpu_tau(self, low, high, stream):
        if stream != rng.STREAM_TAU:
            return real(self, low, high, stream)
        rows = [torch.randint(low, high, (1,), generator=self._generator(i, stream)) for i in self.ids]
        drawn.append(torch.cat(rows))  # made on the CPU, never moved
        return drawn[-1]

    monkeypatch.setattr(rng.KeyedRandom, "randint", cpu_tau)
    module = _module("stage1", "robot-dift")
    with pytest.raises(RuntimeError, match=_CPU_ON_META):
        module(_batch(), step=0, sample_ids=[0, 1])
    assert drawn and drawn[0].device.type == "cpu"  # the failure came after tau was drawn


def test_inference_policy_on_meta_with_history():
    from robot_dift.policy.history import ObservationHistory
    from robot_dift.policy.inference import plan_trajectories

    policy = tiny_policy().eval().to(META)
    h = ObservationHistory.for_policy(policy)
    h.append({c: torch.zeros(64, 64, 3, dtype=torch.uint8) for c in policy.camera_names})
    out = plan_trajectories(policy, [h], ["push"])
    assert out.shape == (1, 16, 4) and out.device == META
