"""The VLA (OpenVLA's architecture, any tower): action tokenizer, normalisation, prompt layout, label
mask, OpenVLA checkpoint names on the meta device, overfitting + greedy decoding, train/resume/export,
eval and serve of a saved VLA, one-line errors."""

import json

import numpy as np
import pytest
import torch

from robot_dift.constants import ACTION, OBS_IMAGES, TASK
from robot_dift.vla.model import IGNORE_INDEX, VLAPolicy, prompt_text
from robot_dift.vla.presets import resolve_vla
from robot_dift.vla.tokenizer import ActionNormalizer, ActionTokenizer

IDENTITY = ActionNormalizer((-1.0,) * 4, (1.0,) * 4, (True,) * 4)


@pytest.fixture(scope="module")
def tiny_vla() -> VLAPolicy:
    torch.manual_seed(0)
    return VLAPolicy(resolve_vla("tiny", ["openvla"], action_dim=4, mode="full"), IDENTITY)


# -- action tokenizer and normalisation ---------------------------------------------------------------
def test_action_tokens_are_the_last_256_ids_and_decode_to_bin_centres():
    tok = ActionTokenizer(vocab_size=32000)
    # edges linspace(-1, 1, 256): step 2/255; digitize -> 1..256; id = 32000 - bin
    a = np.array([-1.0, -2.0, 1.0, 5.0, 0.0, 1 / 255 + 1e-6])
    bins = tok.bins(a)
    np.testing.assert_array_equal(bins, [1, 1, 256, 256, 128, 129])  # -1 -> 1, 1 -> 256 (clipped first)
    ids = tok.encode(a)
    assert ids.tolist() == [31999, 31999, 31744, 31744, 31872, 31871]
    centres = tok.decode(ids)
    step = 2 / 255  # edges e_k = -1 + k step; 0.0 lies in [e_127, e_128) = [-1/255, 1/255): centre 0
    expected = [-1 + step / 2, -1 + step / 2, 1 - step / 2, 1 - step / 2, 0.0, step]
    # id 31744 (bin 256) -> index clip(255, 0, 254) = 254: the last centre, as OpenVLA
    np.testing.assert_allclose(centres.numpy(), expected, atol=1e-6)
    assert (
        tok.first_id == 31744
        and bool(tok.is_action(torch.tensor(31744)))
        and not bool(tok.is_action(torch.tensor(31743)))
    )
    # every centre round-trips exactly; the round trip error of any value is at most half a bin
    np.testing.assert_allclose(tok.decode(tok.encode(tok.centres)).numpy(), tok.centres, atol=1e-6)
    x = np.random.default_rng(0).uniform(-1, 1, 1000)
    assert np.abs(tok.decode(tok.encode(x)).numpy() - x).max() <= step / 2 + 1e-6


def test_q01_q99_normalisation_its_inverse_and_the_gripper_mask():
    norm = ActionNormalizer(q01=(0.0, -2.0, 0.0), q99=(4.0, 2.0, 1.0), mask=(True, True, False))
    x = torch.tensor([[1.0, 0.0, 0.3], [4.0, -3.0, 1.0], [8.0, 2.0, -1.0]])
    y = norm.normalize(x)
    # 2 (x - q01) / (q99 - q01 + 1e-8) - 1, clipped; the gripper (mask False) passes through
    expected = torch.tensor([[-0.5, 0.0, 0.3], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0]])
    torch.testing.assert_close(y, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(norm.unnormalize(expected[:1]), x[:1], atol=1e-6, rtol=0)
    torch.testing.assert_close(
        norm.unnormalize(torch.tensor([[1.0, -1.0, 0.7]])), torch.tensor([[4.0, -2.0, 0.7]])
    )
    fitted = ActionNormalizer.from_actions(np.linspace(0, 100, 101)[:, None].repeat(2, 1), gripper_dims=(-1,))
    assert fitted.q01 == pytest.approx((1.0, 1.0)) and fitted.q99 == pytest.approx((99.0, 99.0))
    assert fitted.mask == (True, False)
    assert ActionNormalizer.from_dict(norm.to_dict()) == norm
    with pytest.raises(ValueError, match="dimension 2; the normaliser was fitted on 3"):
        norm.normalize(torch.zeros(1, 2))


# -- the prompt, its layout and the label mask -----------------------------------------------------
def test_prompt_layout_is_bos_then_patches_then_text(tiny_vla):
    vla = tiny_vla
    assert (
        prompt_text("Press the button.")
        == "In: What action should the robot take to press the button?\nOut: "
    )
    ids = vla.prompt_ids(["press the button"])[0]
    assert ids[0] == vla.tokenizer.bos_token_id
    assert vla.tokenizer.decode(ids[1:]) == prompt_text("press the button")
    patches = torch.randn(1, 5, vla.language_model.config.hidden_size)
    out = vla.assemble(patches, [ids])
    emb = vla.language_model.get_input_embeddings()(torch.tensor(ids))
    e = out["inputs_embeds"][0]
    assert e.shape[0] == len(ids) + 5
    torch.testing.assert_close(e[0], emb[0])  # BOS
    torch.testing.assert_close(e[1:6], patches[0])  # then the patch embeddings
    torch.testing.assert_close(e[6:], emb[1:])  # then the prompt text
    assert out["attention_mask"].all() and out["position_ids"][0].tolist() == list(range(len(ids) + 5))
    # left padding (batched decoding): the shorter row's padding comes first, positions restart at 0
    rows = vla.prompt_ids(["push", "press the button"])
    left = vla.assemble(torch.randn(2, 5, patches.shape[-1]), rows, left_pad=True)
    pad = len(rows[1]) - len(rows[0])
    assert left["attention_mask"][0, :pad].sum() == 0 and left["attention_mask"][0, pad:].all()
    assert left["position_ids"][0, pad].item() == 0


def test_only_action_tokens_and_eos_carry_loss(tiny_vla):
    vla = tiny_vla
    actions = torch.tensor([[10, 20, 30, 40]]) + vla.action_tokenizer.first_id
    ids, labels = vla.training_rows(["open the drawer"], actions)
    out = vla.assemble(torch.zeros(1, 3, vla.language_model.config.hidden_size), ids, labels)
    lab = out["labels"][0]
    carried = lab[lab != IGNORE_INDEX].tolist()
    assert carried == [*actions[0].tolist(), vla.tokenizer.eos_token_id]
    assert (lab[: len(lab) - 5] == IGNORE_INDEX).all()  # BOS, patches and the prompt carry none
    assert vla.action_tokenizer.is_action(torch.tensor(carried[:4])).all()


# -- OpenVLA's checkpoint --------------------------------------------------------------------------
def test_openvla_7b_names_and_shapes_load_on_the_meta_device():
    from robot_dift.vla.checkpoint import CheckpointMismatchError, load_converted, openvla_names

    with torch.device("meta"):
        vla = VLAPolicy(resolve_vla("paper", ["openvla"], action_dim=7))
    names = openvla_names(vla)
    # OpenVLA-7B: 7.54B parameters; the fused tower 2176 wide, 256 tokens; Llama-2 7B, 32064 rows
    assert sum(torch.Size(s).numel() for s in names.values()) == 7_541_237_184
    assert names["vision_backbone.featurizer.pos_embed"] == (1, 256, 1024)
    assert names["vision_backbone.fused_featurizer.blocks.26.mlp.fc1.weight"] == (4304, 1152)
    assert names["projector.fc1.weight"] == (8704, 2176) and names["projector.fc3.weight"] == (4096, 4096)
    assert names["language_model.model.embed_tokens.weight"] == (32064, 4096)
    state = {k: torch.empty(s, device="meta") for k, s in names.items()}
    load_converted(vla, state, "meta checkpoint")  # strict: no missing, no unexpected, all shapes
    bad = {k: v for k, v in state.items() if k != "language_model.lm_head.weight"}
    bad["vision_backbone.featurizer.extra.weight"] = torch.empty(3, device="meta")
    with pytest.raises(CheckpointMismatchError, match="unexpected tensor.*featurizer.extra.weight"):
        load_converted(vla, bad, "meta checkpoint")
    del bad["vision_backbone.featurizer.extra.weight"]
    with pytest.raises(CheckpointMismatchError, match=r"missing language_model.lm_head.weight"):
        load_converted(vla, bad, "meta checkpoint")


def test_openvla_tensors_convert_into_the_transformers_tower(tiny_vla):
    from robot_dift.vla.checkpoint import from_openvla, load_converted, openvla_names

    vla = VLAPolicy(resolve_vla("tiny", ["openvla"], action_dim=4), IDENTITY)
    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(s, generator=g) for k, s in openvla_names(vla).items()}
    load_converted(vla, state, "tiny checkpoint")
    ours = vla.state_dict()
    d = vla.tower.dino.config.hidden_size
    qkv = state["vision_backbone.featurizer.blocks.1.attn.qkv.weight"]
    torch.testing.assert_close(ours["tower.dino.encoder.layer.1.attention.k_proj.weight"], qkv[d : 2 * d])
    pos = ours["tower.dino.embeddings.position_embeddings"]
    assert (pos[0, 0] == 0).all()  # timm's no_embed_class: the CLS token gets no position
    torch.testing.assert_close(pos[0, 1:], state["vision_backbone.featurizer.pos_embed"][0])
    s = "vision_backbone.fused_featurizer.attn_pool."
    torch.testing.assert_close(
        ours["tower.siglip.head.attention.in_proj_weight"],
        torch.cat([state[s + "q.weight"], state[s + "kv.weight"]]),
    )
    assert set(from_openvla({k: v for k, v in state.items() if k.startswith("language_model.")})) == {
        k for k in ours if k.startswith("language_model.")
    }


# -- towers ------------------------------------------------------------------------------------------
def test_registry_tower_concatenates_parts_by_channel_and_bad_maps_get_one_line():
    from robot_dift.vla.tower import NoPatchTokensError, to_tokens

    cfg = resolve_vla("tiny", ["dinov2:L10", "siglip:L1"], action_dim=4)
    vla = VLAPolicy(cfg, IDENTITY)
    tokens = vla.tower(torch.rand(2, 3, 64, 64), ["a", "b"])
    assert tokens.shape == (2, 64, 64)  # 8 x 8 patches; 32 + 32 channels
    assert vla.projector.fc1.in_features == 64 and vla.projector.fc1.out_features == 256  # 4 x the tower
    assert not any(p.requires_grad for p in vla.tower.parameters())
    with pytest.raises(NoPatchTokensError, match="has no map 'us8'.*L0, L1"):
        VLAPolicy(resolve_vla("tiny", ["siglip:us8"], action_dim=4))
    with pytest.raises(NoPatchTokensError, match="gives no patch tokens.*got shape \\(2, 32\\)"):
        to_tokens(torch.zeros(2, 32), "tower part 0 (pooled)")


# -- overfitting and greedy decoding -----------------------------------------------------------------
def test_tiny_vla_overfits_a_few_steps_and_greedy_decoding_returns_their_actions():
    torch.manual_seed(0)
    norm = ActionNormalizer((-1.0,) * 3, (1.0,) * 3, (True, True, False))
    vla = VLAPolicy(resolve_vla("tiny", ["openvla"], action_dim=3, mode="full"), norm)
    vla.configure_training()
    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (3, 1, 1, 3, 64, 64), dtype=torch.uint8, generator=g)
    tok = vla.action_tokenizer
    actions = tok.decode(tok.encode(torch.rand(3, 3, generator=g) * 2 - 1))  # bin centres: exact targets
    batch = {
        OBS_IMAGES: images,
        TASK: ["press the button", "open the drawer", "push the puck"],
        ACTION: actions[:, None],
    }
    opt = torch.optim.AdamW([p for p in vla.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(60):
        loss, logs = vla.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(logs["action_accuracy"]) == 1.0
    vla.eval()
    pred = vla.predict_action_chunk(batch)  # (B, Ta=1, Da): one action per forward pass
    assert pred.shape == (3, 1, 3)
    torch.testing.assert_close(pred[:, 0], actions, atol=1e-6, rtol=0)
    # batched (left-padded) decoding equals row-by-row decoding
    for i in range(3):
        one = vla.predict_action_chunk({OBS_IMAGES: images[i : i + 1], TASK: batch[TASK][i : i + 1]})
        torch.testing.assert_close(one[0], pred[i])


# -- training on the runner, export, eval and serve ------------------------------------------------
@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    from robot_dift.data.base import Episode
    from robot_dift.data.hdf5 import write_robomimic_hdf5

    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("vla_data") / "demos.hdf5"
    eps = [
        Episode(
            actions=rng.uniform(-1, 1, (5, 4)).astype(np.float32),
            images={
                c: rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8) for c in ("corner", "gripperPOV")
            },
            instruction=["press the button", "open the drawer"][i],
        )
        for i in range(2)
    ]
    write_robomimic_hdf5(path, eps, env_args={"env_name": "synthetic", "type": "test", "env_kwargs": {}})
    return str(path)


def _train_args(demo_file, out, *extra, steps=2):
    return ["train", "vla", "--tower", "openvla", "--data", demo_file, "--out", str(out), "--steps", str(steps),
            "--batch-size", "2", "--save-every", "1", "--log-every", "1", "--tracker", "none", "--quiet", *extra]  # fmt: skip


@pytest.fixture(scope="module")
def trained(demo_file, tmp_path_factory):
    from robot_dift.cli import main

    out = tmp_path_factory.mktemp("vla_run")
    assert main(_train_args(demo_file, out)) == 0
    return out


def test_train_vla_runs_on_the_step_runner_resumes_and_exports_a_policy(trained, demo_file):
    from robot_dift.cli import main
    from robot_dift.policy import load_policy

    summary = json.loads((trained / "train_summary.json").read_text())
    assert summary["stage"] == "vla" and summary["mode"] == "lora" and summary["steps"] == 2
    assert len((trained / "metrics.jsonl").read_text().splitlines()) == 2
    assert main(_train_args(demo_file, trained, "--resume", steps=3)) == 0
    rows = [json.loads(x) for x in (trained / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]  # resumed at step 2, not restarted
    policy = load_policy(trained / "policy")
    assert isinstance(policy, VLAPolicy) and not policy.lora  # LoRA merged into the saved LLM
    stats = json.loads((trained / "policy" / "norm_stats.json").read_text())
    assert stats["robot_dift"]["action"]["mask"] == [True, True, True, False]
    assert (policy.n_obs_steps, policy.horizon, policy.n_action_steps, policy.camera_names) == (
        1,
        1,
        1,
        ("corner",),
    )


def test_a_saved_vla_evaluates_through_robot_dift_eval(trained, tmp_path):
    pytest.importorskip("metaworld")
    from robot_dift.cli import main

    out = tmp_path / "eval"
    argv = ["eval", "--policy", str(trained / "policy"), "--tasks", "button-press-topdown-v3", "--episodes", "1",
            "--max-steps", "3", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    result = json.loads((out / "results.json").read_text())
    assert result["tasks"]["button-press-topdown-v3"]["episodes"] == 1


def test_a_saved_vla_answers_through_the_server(trained):
    from robot_dift.serve.client import PolicyClient
    from robot_dift.serve.server import ServerConfig, load_served_policy, serve_in_background

    policy = load_served_policy(str(trained / "policy"))
    with serve_in_background(policy, config=ServerConfig(seed=0)) as srv:
        with PolicyClient(port=srv.port) as client:
            meta = client.get_server_metadata()
            assert meta["camera_names"] == ["corner"] and meta["n_action_steps"] == 1
            s = meta["image_size"]
            obs = {"images": {"corner": np.zeros((s, s, 3), np.uint8)}, "prompt": "press the button"}
            actions = client.infer(obs)["actions"]
    assert actions.shape == (1, 4) and np.isfinite(actions).all()


def test_action_dim_that_does_not_match_the_data_gets_one_line(demo_file, tmp_path, capsys):
    from robot_dift.cli import main

    assert main(_train_args(demo_file, tmp_path / "r", "--action-dim", "7")) == 2
    err = capsys.readouterr().err
    assert (
        "vla.action_dim=7 does not match the data's action dimension 4" in err
        and len(err.strip().splitlines()) == 1
    )


def test_a_random_weight_tower_part_sees_the_frames_at_their_size_and_a_trained_one_keeps_its_own(tmp_path):
    """cpu-vla at 96 px: the DINO stand-in trained at 96 px beside a random tiny SigLIP (preset size 64)."""
    from robot_dift.encoders import build_encoder
    from robot_dift.presets import resolve_encoder

    for side in (96, 64):
        build_encoder(resolve_encoder("tiny", "dinov2", input_size=side)).save_pretrained(tmp_path / f"d{side}")
    cfg = resolve_vla("tiny", [f"dinov2@{tmp_path / 'd96'}:L2", "siglip:L0"], action_dim=4)
    assert cfg.image_size == 96 and [p.encoder.input_size for p in cfg.tower.parts] == [96, 96]
    tokens = VLAPolicy(cfg, IDENTITY).tower(torch.rand(2, 3, 96, 96), ["a", "b"])
    assert tokens.shape == (2, 144, 64)  # both 12 x 12, as OpenVLA's two ViTs share one grid
    # a part with weights keeps the size it was trained at: its frames are resized to it
    cfg = resolve_vla("tiny", [f"dinov2@{tmp_path / 'd64'}:L2", "siglip:L0"], action_dim=4, image_size=96)
    assert [p.encoder.input_size for p in cfg.tower.parts] == [64, 96]
    with pytest.raises(ValueError, match=r"different token counts \[64, 144\]"):
        VLAPolicy(cfg, IDENTITY).tower(torch.rand(2, 3, 96, 96), ["a", "b"])


def test_dift_vla_reads_a_stage1_exports_s2fpn_and_round_trips_through_its_folder(tmp_path):
    from robot_dift.encoders import build_encoder
    from robot_dift.policy import load_policy
    from robot_dift.presets import get_preset, resolve_encoder
    from robot_dift.readout.s2fpn import S2FPN

    encoder = build_encoder(resolve_encoder("tiny", "robot-dift"))
    fpn = S2FPN(get_preset("tiny").fpn, encoder.map_channels())
    export = tmp_path / "backbone_ema"  # the layout of a Stage I export (encoder + its S2-FPN)
    encoder.save_pretrained(export, extras={"fpn": fpn.config.to_dict()}, tensors={"fpn": fpn.state_dict()})
    cfg = resolve_vla("tiny", [f"robot-dift@{export}"], action_dim=4, mode="projector")
    assert cfg.tower.parts[0].map == "s2fpn"  # an export carrying an S2-FPN: its map by default
    vla = VLAPolicy(cfg, IDENTITY)
    images = torch.rand(2, 3, 64, 64)
    tokens = vla.tower(images, ["press the button"] * 2)
    maps = encoder.forward_inputs(
        encoder.encode_inputs(images), ["press the button"] * 2, fpn.config.maps
    ).maps
    with torch.no_grad():
        expected = fpn(maps).flatten(2).transpose(1, 2)  # (N, h*w, C), row-major
    torch.testing.assert_close(tokens, expected)
    assert tokens.shape == (2, 64, fpn.out_channels)  # 64 px frames -> the tiny U-Net's us8 at 8 x 8
    vla.save_pretrained(tmp_path / "policy")
    again = load_policy(tmp_path / "policy")
    assert isinstance(again, VLAPolicy) and again.tower.kind == "registry"
    obs = {OBS_IMAGES: torch.randint(0, 256, (2, 1, 1, 3, 64, 64), dtype=torch.uint8), TASK: ["push", "pull"]}
    torch.testing.assert_close(again.predict_action_chunk(obs), vla.eval().predict_action_chunk(obs))
