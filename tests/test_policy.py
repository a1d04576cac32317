"""The policy over any registry encoder: exports, round trips, input errors, caches, no encoder branches."""

import ast
import inspect
import json

import pytest
import torch
from helpers import tiny_obs, tiny_policy, tiny_policy_config
from safetensors import safe_open
from safetensors.torch import load_file

from robot_dift.constants import ACTION, OBS_FEATURES, OBS_IMAGES, OBS_LATENTS, TASK
from robot_dift.encoders import load_encoder
from robot_dift.policy import load_policy
from robot_dift.policy.policy import PolicyConfig, RobotDiftPolicy, preprocess_images


def test_backbone_export_has_no_teacher_or_heads_and_reloads(tmp_path):
    policy = tiny_policy().eval()
    policy.save_encoder_export(tmp_path / "bb")
    files = sorted(
        p.relative_to(tmp_path / "bb").as_posix() for p in (tmp_path / "bb").rglob("*") if p.is_file()
    )
    assert not any("teacher" in f or "head" in f for f in files), files
    assert set(load_file(str(tmp_path / "bb" / "student.safetensors"))) == {"timestep"}
    assert set(load_file(str(tmp_path / "bb" / "fpn.safetensors"))) == set(policy.fpn.state_dict())
    with safe_open(str(tmp_path / "bb" / "unet" / "diffusion_pytorch_model.safetensors"), "pt") as f:
        n_unet = len(list(f.keys()))
    assert n_unet == len(policy.encoder.student.unet.state_dict())  # exactly one U-Net: the Student
    record = json.loads((tmp_path / "bb" / "encoder.json").read_text())
    assert record["name"] == "robot-dift" and record["fpn"]["maps"] == ["us3", "us6", "us8"]
    encoder = load_encoder(tmp_path / "bb").eval()
    images = torch.rand(3, 3, 64, 64)
    with torch.no_grad():
        a = policy.encoder(images, ["a", "b", "c"])
        b = encoder(images, ["a", "b", "c"])
    assert all(torch.equal(a[k], b[k]) for k in a)
    # Stage II starts its S2-FPN from the export's
    stage2 = RobotDiftPolicy(tiny_policy_config(encoder_source=str(tmp_path / "bb"), freeze_encoder=True))
    assert all(torch.equal(stage2.fpn.state_dict()[k], v) for k, v in policy.fpn.state_dict().items())
    with pytest.raises(FileNotFoundError, match="encoder.json"):
        load_encoder(tmp_path)


def test_stage2_refuses_an_fpn_the_export_did_not_build(tmp_path):
    tiny_policy().save_encoder_export(tmp_path / "bb")
    cfg = tiny_policy_config(encoder_source=str(tmp_path / "bb"), freeze_encoder=True)
    with pytest.raises(ValueError, match="--fresh-fpn"):
        RobotDiftPolicy(cfg.replace(fpn=cfg.fpn.replace(maps=("us6", "us8", "us10"))))
    fresh = RobotDiftPolicy(
        cfg.replace(fpn=cfg.fpn.replace(maps=("us6", "us8", "us10")), init_fpn_from_export=False)
    )
    assert fresh.config.fpn.maps == ("us6", "us8", "us10")


def test_policy_roundtrip_same_actions(tmp_path):
    policy = tiny_policy().eval()
    policy.set_normalization(torch.tensor([-2.0, -1, 0, 0]), torch.tensor([2.0, 1, 1, 0]))  # a constant dim
    obs = tiny_obs()
    a = policy.predict_action_chunk(obs, torch.Generator().manual_seed(7))
    policy.save_pretrained(tmp_path / "pol")
    cfg = json.loads((tmp_path / "pol" / "policy_config.json").read_text())
    assert cfg["n_obs_steps"] == 2 and cfg["horizon"] == 16 and cfg["n_action_steps"] == 8
    assert cfg["encoder"]["name"] == "robot-dift" and cfg["encoder"]["source"] == "encoder"
    reloaded = load_policy(tmp_path / "pol")
    b = reloaded.predict_action_chunk(obs, torch.Generator().manual_seed(7))
    assert a.shape == (2, 8, 4) and torch.equal(a, b)
    assert torch.all(a[..., 3] == 0)  # constant action dim comes back exactly


def test_policy_loads_from_a_hub_id_through_the_local_cache(tmp_path, monkeypatch):
    """The hub path, offline: a cache laid out as huggingface_hub writes it, then `load_policy("org/name")`."""
    policy = tiny_policy().eval()
    obs = tiny_obs(1)
    a = policy.predict_action_chunk(obs, torch.Generator().manual_seed(1))
    cache = tmp_path / "hub"
    repo = cache / "models--robot-dift--tiny-policy"
    commit = "0" * 40
    policy.save_pretrained(repo / "snapshots" / commit)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    b = load_policy("robot-dift/tiny-policy").predict_action_chunk(obs, torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    from robot_dift.hub import WeightsUnavailableError

    with pytest.raises(WeightsUnavailableError, match="not in the local Hugging Face cache"):
        load_policy("robot-dift/not-there")


def test_executed_slice_is_diffusion_policy_s():
    policy = tiny_policy(n_obs_steps=2, horizon=16, n_action_steps=8).eval()
    obs = tiny_obs(1)
    traj = policy.predict_trajectory(obs, torch.Generator().manual_seed(1))
    chunk = policy.predict_action_chunk(obs, torch.Generator().manual_seed(1))
    assert torch.equal(chunk, traj[:, 1:9])


def test_policy_input_errors():
    policy = tiny_policy()
    obs = tiny_obs()
    with pytest.raises(ValueError, match="To=2, V=2"):
        policy.predict_action_chunk({**obs, OBS_IMAGES: obs[OBS_IMAGES][:, :, :1]})
    with pytest.raises(ValueError, match="uint8"):
        policy.predict_action_chunk({**obs, OBS_IMAGES: obs[OBS_IMAGES].float()})
    with pytest.raises(ValueError, match="instruction"):
        policy.predict_action_chunk({OBS_IMAGES: obs[OBS_IMAGES], TASK: "one string"})
    cfg = tiny_policy_config()
    with pytest.raises(ValueError, match="exceeds"):
        cfg.replace(n_obs_steps=2, horizon=8, n_action_steps=8)
    with pytest.raises(ValueError, match="cannot feed readout 'native'|allowed"):
        cfg.replace(readout_kind="nativ")
    with pytest.raises(ValueError, match="unknown encoder 'robot-dfit' \\(did you mean 'robot-dift'\\?\\)"):
        PolicyConfig.from_dict({**cfg.to_dict(), "encoder": {**cfg.encoder.to_dict(), "name": "robot-dfit"}})
    with pytest.raises(
        ValueError, match="unknown PolicyConfig keys 'horizn' \\(did you mean 'horizon'\\?\\)"
    ):
        PolicyConfig.from_dict({**cfg.to_dict(), "horizn": 16})


def test_one_encoder_pass_serves_policy_and_alignment():
    policy = tiny_policy().train()
    calls = []
    h = policy.encoder.student.unet.register_forward_hook(lambda *a: calls.append(1))
    h2 = policy.encoder.student.unet.mid_block.register_forward_hook(lambda *a: calls.append("mid"))
    batch = {**tiny_obs(), ACTION: torch.randn(2, 16, 4)}
    loss, feats = policy.compute_loss(batch, extra_maps=("mid", "us10"))
    h.remove()
    h2.remove()
    assert calls == ["mid"]  # one pass (early-stopped, so the U-Net's own forward hook never fires)
    assert set(feats.maps) == {"us3", "us6", "us8", "mid", "us10"}
    assert feats.inputs.shape == (2 * 2 * 2, 4, 16, 16)  # z0 of every image
    loss.backward()
    assert policy.encoder.student.timestep.grad is not None


def test_frozen_encoder_stays_frozen():
    policy = tiny_policy(freeze_encoder=True)
    policy.train()
    assert not policy.encoder.training and not any(p.requires_grad for p in policy.encoder.parameters())
    assert policy.fpn.training


def test_cached_inputs_give_the_same_actions_as_images():
    policy = tiny_policy().eval()
    obs = tiny_obs()
    latents = policy.encode_inputs(obs[OBS_IMAGES])  # (B, To, V, 4, 16, 16)
    assert latents.shape == (2, 2, 2, 4, 16, 16)
    a = policy.predict_trajectory(obs, torch.Generator().manual_seed(3))
    b = policy.predict_trajectory({OBS_LATENTS: latents, TASK: obs[TASK]}, torch.Generator().manual_seed(3))
    assert torch.allclose(a, b, atol=1e-5)


def test_cached_maps_give_the_same_actions_as_images():
    policy = tiny_policy(freeze_encoder=True).eval()
    obs = tiny_obs()
    tasks_per_image = [t for t in obs[TASK] for _ in range(2 * 2)]
    images = preprocess_images(obs[OBS_IMAGES], policy.encoder.input_size).flatten(0, 2)  # (B To V, 3, S, S)
    maps = policy.encoder(images, tasks_per_image)
    cached = {k: m.reshape(2, 2, 2, *m.shape[1:]) for k, m in maps.items()}  # (B, To, V, C, H, W)
    a = policy.predict_trajectory(obs, torch.Generator().manual_seed(4))
    b = policy.predict_trajectory({OBS_FEATURES: cached, TASK: obs[TASK]}, torch.Generator().manual_seed(4))
    assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(KeyError, match="us8"):
        policy.predict_trajectory({OBS_FEATURES: {"us3": cached["us3"]}, TASK: obs[TASK]})


def test_resnet_reference_trains_from_scratch_and_roundtrips(tmp_path):
    policy = tiny_policy("resnet18-gn", "native", encoder_fields={"width": 16}).eval()
    assert policy.encoder.map_channels()["res4"] == 128 and policy.config.fpn.maps == ("res4",)
    assert policy.name == "DP ResNet-18-GN/4 (width 16) [native]"
    obs = tiny_obs()
    a = policy.predict_action_chunk(obs, torch.Generator().manual_seed(2))
    policy.train()
    loss, _ = policy.compute_loss({**obs, ACTION: torch.randn(2, 16, 4)})
    loss.backward()
    assert policy.encoder.stem[0].weight.grad is not None  # trained from scratch
    policy.eval().save_pretrained(tmp_path / "dp")
    b = load_policy(tmp_path / "dp").predict_action_chunk(obs, torch.Generator().manual_seed(2))
    assert torch.equal(a, b)


def test_readout_kinds_build_what_they_name():
    concat = tiny_policy(readout="concat")
    assert concat.config.fpn.mode == "concat" and "concat" in concat.fpn.laterals
    single = tiny_policy(readout="single", fpn_maps=("us6",))
    assert single.config.fpn.maps == ("us6",) and single.fpn.fusions is None
    native = tiny_policy("dinov2", readout="native")
    assert native.config.fpn.maps == ("L11",) and native.config.fpn.mode == "single"
    with pytest.raises(ValueError, match="exactly one map"):
        tiny_policy(readout="single")


def test_the_policy_module_holds_no_encoder_type_branch():
    """Diffusion Policy's O(N + M): no encoder name or encoder class is tested inside the policy."""
    import robot_dift.encoders as encoders
    import robot_dift.policy.policy as module
    from robot_dift.encoders import ENCODERS

    tree = ast.parse(inspect.getsource(module))
    names = set(ENCODERS) | {"robot_dift", "dp_resnet"}
    classes = {name for name in dir(encoders) if isinstance(getattr(encoders, name), type)} | {
        spec.encoder_class.__name__ for spec in ENCODERS.values()
    }
    classes -= {"Encoder", "EncoderConfig", "EncoderOutput", "EncoderSpec"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            consts = {
                c.value for c in ast.walk(node) if isinstance(c, ast.Constant) and isinstance(c.value, str)
            }
            assert not consts & names, f"line {node.lineno}: compares with {consts & names}"
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance":
            used = {n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name)}
            assert not used & classes, f"line {node.lineno}: isinstance on an encoder class {used & classes}"
        if isinstance(node, ast.Name):
            assert node.id not in classes, f"line {node.lineno}: the policy names encoder class {node.id}"
