"""ONNX export of the deployed path and the ONNX Runtime policy, against torch on the tiny preset.

Tolerance: |ONNX Runtime - torch| <= 1e-4 (absolute, fp32) for latents, embeddings, the denoiser's
epsilon and the planned raw actions (measured here: ~5e-6 at most).
"""

import builtins

import pytest
import torch
from helpers import tiny_obs, tiny_policy

from robot_dift.export.graphs import truncated_unet_maps
from robot_dift.export.onnx import require_onnx

TOL = 1e-4


@pytest.mark.parametrize("maps", [("us3", "us6", "us8"), ("mid",), ("us1", "us5"), ("us2", "us9"), ("us10",)])
def test_truncated_forward_equals_the_hook_path(tiny_components, maps):
    from robot_dift.backbone.unet_maps import UNetFeatureExtractor

    unet = tiny_components.unet.eval()
    z, ctx = torch.randn(2, 4, 16, 16), torch.randn(2, 77, 64)
    t = torch.full((2,), 261.0)
    with torch.no_grad():
        ref = UNetFeatureExtractor(unet)(z, t, ctx, maps)
        got = truncated_unet_maps(unet, z, t, ctx, maps)
    assert list(got) == list(maps) and all(torch.equal(got[k], ref[k]) for k in maps)


def test_a_clear_error_without_onnxruntime(monkeypatch):
    real = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "onnxruntime":
            raise ImportError("No module named 'onnxruntime'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match=r"needs onnxruntime: pip install 'robot-dift\[onnx\]'"):
        require_onnx("ONNX Runtime inference")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from robot_dift.export.onnx import export_onnx

    root = tmp_path_factory.mktemp("onnx")
    torch.manual_seed(0)
    policy = tiny_policy()
    policy.set_normalization(-2 * torch.ones(4), 3 * torch.ones(4))
    policy.save_pretrained(root / "policy")
    manifest = export_onnx(
        root / "policy", root / "policy_onnx", optimize=False
    )  # optimize: export time only
    return root, manifest


def test_every_graph_matches_torch(exported):
    _, manifest = exported
    assert {g["exporter"] for g in manifest["graphs"].values()} == {"dynamo"}
    for name, check in manifest["parity"].items():
        assert check["max_abs_err"] <= TOL, (name, check)
        assert check["max_abs_ref"] > 0.01, name  # not a trivial all-zero comparison


@pytest.mark.parametrize("sampler", ["loop", "unrolled"])
def test_onnx_policy_plans_what_torch_plans(exported, sampler):
    from robot_dift.export.onnx_runtime import load_onnx_policy
    from robot_dift.policy import load_policy
    from robot_dift.policy.history import ObservationHistory
    from robot_dift.policy.inference import plan_trajectories

    root, _ = exported
    ref = load_policy(root / "policy")
    onnx = load_onnx_policy(root / "policy_onnx", threads=1, sampler=sampler)
    assert (onnx.n_obs_steps, onnx.horizon, onnx.action_dim, onnx.camera_names) == (
        ref.n_obs_steps,
        ref.horizon,
        ref.action_dim,
        ref.camera_names,
    )
    obs = tiny_obs(b=3)  # dynamic batch: 3 rows, 6 frames (the export saw 2)
    gens = lambda: [torch.Generator().manual_seed(i) for i in range(3)]
    expected = ref.predict_trajectory(obs, gens())
    assert expected.abs().max() > 0.5
    torch.testing.assert_close(onnx.predict_trajectory(obs, gens()), expected, atol=TOL, rtol=0)
    torch.testing.assert_close(
        onnx.predict_action_chunk(obs, gens()), ref.predict_action_chunk(obs, gens()), atol=TOL, rtol=0
    )

    # eval / serve: histories, each frame embedded once, per-row generators
    def histories():  # frames cache their embeddings: one set per policy
        out = []
        for b in range(2):
            h = ObservationHistory.for_policy(onnx)
            for step in range(2):
                images = obs["observation.images"][b, step]  # (V, 3, h, w)
                h.append({c: images[v].permute(1, 2, 0).numpy() for v, c in enumerate(onnx.camera_names)})
            out.append(h)
        return out

    tasks = obs["task"][:2]
    planned = plan_trajectories(onnx, histories(), tasks, gens()[:2])
    torch.testing.assert_close(
        planned, plan_trajectories(ref, histories(), tasks, gens()[:2]), atol=TOL, rtol=0
    )


def test_export_cli_and_errors(exported, tmp_path, capsys):
    from robot_dift import cli
    from robot_dift.export.onnx import export_policy_onnx

    with pytest.raises(SystemExit) as exc:
        cli.main(["export-onnx", "--help"])
    assert exc.value.code == 0 and "--opset" in capsys.readouterr().out
    assert cli.main(["export-onnx", "--policy", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "not a saved policy" in capsys.readouterr().err
    with pytest.raises(ValueError, match="exports Robot-DIFT policies"):
        export_policy_onnx(tiny_policy("dinov2"), tmp_path / "d")
    with pytest.raises(FileNotFoundError, match="not an ONNX policy export"):
        from robot_dift.export.onnx_runtime import load_onnx_policy

        load_onnx_policy(tmp_path)


def test_serve_runs_the_onnx_export(exported):
    """`robot-dift serve --runtime onnx`: the server drives the ONNX Runtime policy like the torch one."""
    import numpy as np

    from robot_dift.serve.client import PolicyClient
    from robot_dift.serve.server import ServerConfig, load_served_policy, serve_in_background

    root, _ = exported
    onnx_dir = root / "policy_onnx"
    policy = load_served_policy(str(onnx_dir), runtime="onnx")
    with (
        serve_in_background(policy, config=ServerConfig(seed=0)) as srv,
        PolicyClient(port=srv.port) as client,
    ):
        meta = client.get_server_metadata()
        s = meta["image_size"]
        reply = client.infer(
            {"images": {c: np.zeros((s, s, 3), np.uint8) for c in meta["camera_names"]}, "prompt": "p"}
        )
    assert (
        reply["actions"].shape == (meta["actions_length"], meta["action_dim"])
        and np.isfinite(reply["actions"]).all()
    )
    with pytest.raises(ValueError, match="fp32 on the CPU"):
        load_served_policy(str(onnx_dir), dtype="bf16", runtime="onnx")
