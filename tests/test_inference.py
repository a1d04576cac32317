import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import tiny_policy

from robot_dift.constants import OBS_IMAGES, OBS_STATE, TASK
from robot_dift.policy.inference import InferenceSession, prepare_for_inference

CAMS = ("corner", "gripperPOV")


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    p = tiny_policy(camera_names=CAMS, use_state=True, state_dim=3).eval()
    p.set_normalization([-2.0, -1.0, 0.0, 0.0], [2.0, 1.0, 1.0, 5.0], [-1.0, 0.0, -3.0], [1.0, 2.0, 3.0])
    return p


def _frames(n, seed=0):
    """(n, V, 3, 64, 64) uint8 smooth images (closer to camera frames than white noise)."""
    g = torch.Generator().manual_seed(seed)
    x = F.interpolate(torch.rand(n * len(CAMS), 3, 8, 8, generator=g), size=64, mode="bilinear")
    return (x * 255).round().to(torch.uint8).reshape(n, len(CAMS), 3, 64, 64)


def _camera_dict(frame):
    return {cam: frame[v].permute(1, 2, 0).numpy() for v, cam in enumerate(CAMS)}  # (h, w, 3) per camera


def _rel(a, b):
    return float((a.float() - b.float()).norm() / b.float().norm())


def test_bf16_error_of_features_and_actions_is_bounded(policy):
    fast = prepare_for_inference(copy.deepcopy(policy), "bf16")
    frames, tasks = _frames(4), ["push the button"] * 4
    obs = {OBS_IMAGES: _frames(4, 1).reshape(2, 2, *frames.shape[1:]), TASK: ["push", "pull"]}
    obs[OBS_STATE] = torch.tensor([[[0.1, 0.5, 1.0], [0.2, 0.4, -1.0]], [[0.0, 1.0, 2.0], [0.3, 1.5, 0.0]]])
    with torch.inference_mode():
        emb32, feats32 = policy.encode_frames(frames, tasks)
        emb16, feats16 = fast.encode_frames(frames, tasks)
        act32 = policy.predict_trajectory(obs, torch.Generator().manual_seed(3))
        act16 = fast.predict_trajectory(obs, torch.Generator().manual_seed(3))
    assert feats16.maps["us8"].dtype == torch.bfloat16 and emb16.dtype == torch.float32
    # measured on the tiny random-weight preset (seeds 0-5): z0 0.9%, maps 4.6-7.7% (us3 worst; the
    # tiny U-Net's one-channel GroupNorm groups amplify rounding), embedding 0.5%, actions 0.15%
    assert 1e-4 < _rel(feats16.inputs, feats32.inputs) < 0.02
    for name in ("us3", "us6", "us8"):
        assert 1e-3 < _rel(feats16.maps[name], feats32.maps[name]) < 0.10, name
    assert 1e-4 < _rel(emb16, emb32) < 0.02
    assert 1e-5 < _rel(act16, act32) < 0.01


def test_prepare_keeps_head_normalisation_and_rope_in_fp32(policy):
    fast = prepare_for_inference(copy.deepcopy(policy), "bf16")
    assert fast.encoder.student.unet.dtype == torch.bfloat16
    assert fast.encoder.latents.vae.dtype == torch.bfloat16
    assert next(fast.readout.parameters()).dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in fast.head.parameters())
    assert fast.action_norm.min.dtype == torch.float32 and fast.state_norm.max.dtype == torch.float32
    assert fast.readout.cross_attn.rope.inv_freq.dtype == torch.float32
    assert fast.encoder.student.timestep.dtype == torch.float32
    assert not any(p.requires_grad for p in fast.parameters()) and not fast.training
    # re-preparing in fp32 removes the embedding cast hook and casts back
    prepare_for_inference(fast, "fp32")
    assert fast.encoder.student.unet.dtype == torch.float32 and not fast.readout._forward_hooks


def test_prepare_sets_sdpa_attention(policy):
    from diffusers.models.attention_processor import AttnProcessor, AttnProcessor2_0

    p = copy.deepcopy(policy)
    p.encoder.student.unet.set_attn_processor(AttnProcessor())
    p.encoder.text.text_model.set_attn_implementation("eager")
    prepare_for_inference(p, "fp32")
    procs = list(p.encoder.student.unet.attn_processors.values()) + list(
        p.encoder.latents.vae.attn_processors.values()
    )
    assert procs and all(isinstance(x, AttnProcessor2_0) for x in procs)
    assert p.encoder.text.text_model.config._attn_implementation == "sdpa"
    assert p.readout_text.text_model.config._attn_implementation == "sdpa"


def test_prepare_rejects_bad_options(policy):
    p = copy.deepcopy(policy)
    with pytest.raises(ValueError, match="allowed: auto, fp32, bf16, fp16"):
        prepare_for_inference(p, "float8")
    with pytest.raises(ValueError, match="fp16.*CUDA"):
        prepare_for_inference(p, "fp16")
    with pytest.raises(ValueError, match="cuda_graphs=True needs the policy on a CUDA device"):
        prepare_for_inference(p, "fp32", compile=True, cuda_graphs=True)


def test_session_equals_predict_trajectory(policy):
    frames = _frames(4, seed=5)
    states = np.array([[0.1, 0.5, 1.0], [0.2, 0.4, -1.0], [0.0, 1.0, 2.0], [0.5, 1.5, 0.0]], np.float32)
    session = InferenceSession(policy)
    session.reset()
    for t in range(4):
        session.observe(_camera_dict(frames[t]), "push the button", states[t])
        prev = max(t - 1, 0)  # at t = 0 the first frame fills the To = 2 history
        batch = {
            OBS_IMAGES: torch.stack([frames[prev], frames[t]])[None],  # (1, To, V, 3, h, w)
            OBS_STATE: torch.from_numpy(states[[prev, t]])[None],  # (1, To, Ds)
            TASK: ["push the button"],
        }
        with torch.inference_mode():
            want = policy.predict_trajectory(batch, torch.Generator().manual_seed(t))[0]  # (H, Da)
            chunk = policy.predict_action_chunk(batch, torch.Generator().manual_seed(t))[0]
        got = session.plan(torch.Generator().manual_seed(t))
        assert got.shape == (16, 4)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(
            session.action_chunk(torch.Generator().manual_seed(t)), chunk, atol=1e-5, rtol=1e-5
        )
        with torch.inference_mode():
            torch.testing.assert_close(session.conditioning(), policy.encode_obs(batch), atol=1e-6, rtol=1e-5)


def test_history_reuse_runs_the_backbone_once_per_new_frame(policy):
    images_seen = []
    handle = policy.encoder.student.register_forward_hook(lambda m, i, o: images_seen.append(i[0].shape[0]))
    try:
        session = InferenceSession(policy)
        frames = _frames(5, seed=2)
        for t in range(5):
            session.observe(_camera_dict(frames[t]), "open the drawer", [0.0, 1.0, 0.0])
            session.plan()
        assert images_seen == [len(CAMS)] * 5  # one new frame (V views, one pass) per plan, older reused
        assert session.backbone_calls == 5 and session.frames_embedded == 5
        session.plan()  # re-plan without a new observation: nothing to embed
        assert len(images_seen) == 5
        # a new instruction conditions every frame in the window again (as encode_obs would)
        session.observe(_camera_dict(frames[0]), "close the drawer", [0.0, 1.0, 0.0])
        session.plan()
        assert images_seen[-1] == 2 * len(CAMS)
        # frames never planned on are never embedded; reset forgets the history
        session.reset()
        for t in range(5):
            session.observe(_camera_dict(frames[t]), "open the drawer", [0.0, 1.0, 0.0])
        session.plan()
        assert images_seen[-1] == 2 * len(CAMS) and session.frames_embedded == 2
    finally:
        handle.remove()


def test_session_input_errors(policy):
    session = InferenceSession(policy)
    frame = _camera_dict(_frames(1)[0])
    with pytest.raises(RuntimeError, match="observe"):
        session.plan()
    with pytest.raises(KeyError, match="missing \\['gripperPOV'\\]"):
        session.observe({"corner": frame["corner"]}, "push", [0, 0, 0])
    with pytest.raises(ValueError, match="expected \\(h, w, 3\\) uint8"):
        session.observe({**frame, "corner": frame["corner"].astype(np.float32)}, "push", [0, 0, 0])
    with pytest.raises(ValueError, match="expected \\(h, w, 3\\) uint8, got \\(3, 64, 64\\)"):
        session.observe({**frame, "corner": frame["corner"].transpose(2, 0, 1)}, "push", [0, 0, 0])
    with pytest.raises(ValueError, match="uses proprioception"):
        session.observe(frame, "push")
    with pytest.raises(ValueError, match="shape \\(3,\\)"):
        session.observe(frame, "push", [0.0, np.nan, 1.0, 2.0])
    with pytest.raises(TypeError, match="one instruction string"):
        session.observe(frame, ["push"], [0, 0, 0])


@pytest.mark.slow
def test_compiled_policy_matches_eager(policy):
    eager = copy.deepcopy(policy)
    compiled = prepare_for_inference(copy.deepcopy(policy), "fp32", compile=True)
    frames = _frames(2, seed=7)
    with torch.inference_mode():
        want, _ = eager.encode_frames(frames, ["push"] * 2)
        got, _ = compiled.encode_frames(frames, ["push"] * 2)
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
