"""The fast latent encoder: TAESD's output convention, Robot-DIFT with latent_encoder="tiny" (load,
export, reload, errors, the Teacher's latents), and the distillation command (train, resume, export)."""

import json

import numpy as np
import pytest
import torch
from diffusers import AutoencoderTiny

from robot_dift.backbone.latents import (
    LATENT_ENCODER_DIR,
    TinyLatentEncoder,
    load_tiny_autoencoder,
    tiny_autoencoder_config,
    tiny_autoencoder_for,
)
from robot_dift.backbone.sd import check_model_folder
from robot_dift.data.base import Episode
from robot_dift.data.hdf5 import write_robomimic_hdf5
from robot_dift.encoders import build_encoder, load_encoder
from robot_dift.encoders.robot_dift import RobotDiftConfig
from robot_dift.presets import resolve_encoder, resolve_train
from robot_dift.rng import KeyedRandom


@pytest.fixture(scope="module")
def taesd_folder(tmp_path_factory, tiny_components):
    """A TAESD-layout folder (diffusers AutoencoderTiny, scaling_factor 1.0) for the tiny VAE's latents."""
    path = tmp_path_factory.mktemp("taesd") / "taesd"
    tiny_autoencoder_for(tiny_components.vae, width=16, seed=3).save_pretrained(path)
    return path


def test_tiny_output_convention_is_diffusers_encode_times_scaling_factor():
    torch.manual_seed(0)
    ae = AutoencoderTiny(**tiny_autoencoder_config(4, 4, 16))
    assert ae.config.scaling_factor == 1.0  # TAESD: the encoder returns SD-scaled latents itself
    x01 = torch.rand(2, 3, 32, 32)
    z = TinyLatentEncoder(ae)(x01, "0_1")
    # diffusers: AutoencoderTiny.encode takes [-1, 1] (EncoderTiny maps it to TAESD's [0, 1] inside)
    # (allclose: TinyLatentEncoder runs its convolutions channels-last, another kernel choice)
    torch.testing.assert_close(
        z, ae.encode(x01 * 2 - 1).latents * ae.config.scaling_factor, atol=1e-6, rtol=1e-5
    )
    assert z.shape == (2, 4, 8, 8)
    scaled = AutoencoderTiny(**{**tiny_autoencoder_config(4, 4, 16), "scaling_factor": 0.5})
    scaled.load_state_dict(ae.state_dict())
    assert torch.allclose(TinyLatentEncoder(scaled)(x01), 0.5 * z)
    assert tiny_autoencoder_config(8)["num_encoder_blocks"] == (1, 3, 3, 3)  # TAESD's default for SD
    with pytest.raises(ValueError, match="downsample_factor=3"):
        tiny_autoencoder_config(3)
    with pytest.raises(ValueError, match="divisible by the encoder factor 4"):
        TinyLatentEncoder(ae)(torch.rand(1, 3, 30, 30))
    with pytest.raises(ValueError, match="must lie in"):
        TinyLatentEncoder(ae)(torch.rand(1, 3, 32, 32) * 2)


def test_robot_dift_with_tiny_latents_loads_exports_and_reloads(tmp_path, taesd_folder):
    config = resolve_encoder(
        "tiny", "robot-dift", latent_encoder="tiny", latent_encoder_source=str(taesd_folder)
    )
    encoder = build_encoder(config).eval()
    assert isinstance(encoder.latents, TinyLatentEncoder)
    images = torch.rand(2, 3, 64, 64)
    z0 = encoder.encode_inputs(images)
    torch.testing.assert_close(
        z0, load_tiny_autoencoder(taesd_folder).encode(images * 2 - 1).latents, atol=1e-6, rtol=1e-5
    )
    assert z0.shape == encoder.vae_latents(images).shape  # the U-Net's latent shape
    maps = encoder(images, ["press the button"] * 2)
    encoder.save_pretrained(tmp_path / "export")
    check_model_folder(tmp_path / "export")  # still a complete diffusers layout (the SD VAE in vae/)
    assert (tmp_path / "export" / LATENT_ENCODER_DIR / "config.json").is_file()
    record = json.loads((tmp_path / "export" / "encoder.json").read_text())["config"]
    assert record["latent_encoder"] == "tiny" and record["latent_encoder_source"] is None
    reloaded = load_encoder(tmp_path / "export").eval()
    assert torch.equal(reloaded.encode_inputs(images), z0)  # the export's own latent_encoder/
    again = reloaded(images, ["press the button"] * 2)
    assert all(torch.allclose(again[k], maps[k], atol=1e-6) for k in maps)
    # the preset resolve path (Stage II on the export, or a fresh stage): the option reaches the policy
    cfg = resolve_train(
        "stage2", "tiny", data=("x.hdf5",), out=str(tmp_path / "r"), encoder_source=str(tmp_path / "export")
    )
    assert cfg.policy.encoder.latent_encoder == "tiny"

    import shutil

    shutil.rmtree(tmp_path / "export" / LATENT_ENCODER_DIR)
    with pytest.raises(FileNotFoundError, match="lacks its latent_encoder/"):
        load_encoder(tmp_path / "export")


def test_tiny_latent_option_errors(tiny_folder, tmp_path):
    with pytest.raises(ValueError, match="needs latent_encoder_source"):
        build_encoder(RobotDiftConfig(source=str(tiny_folder), latent_encoder="tiny"))
    with pytest.raises(FileNotFoundError, match="no tiny latent encoder in"):
        build_encoder(
            RobotDiftConfig(
                source=str(tiny_folder), latent_encoder="tiny", latent_encoder_source=str(tmp_path)
            )
        )
    with pytest.raises(ValueError, match="read only with latent_encoder='tiny'"):
        RobotDiftConfig(source=str(tiny_folder), latent_encoder_source=str(tmp_path))
    with pytest.raises(ValueError, match="latent_encoder='taesd'"):
        RobotDiftConfig(latent_encoder="taesd")


@pytest.mark.parametrize("teacher_latents", ["vae", "student"])
def test_the_teacher_reads_the_latents_it_is_told_to(taesd_folder, teacher_latents):
    from robot_dift.distill.manifold import DistillConfig

    config = resolve_encoder(
        "tiny",
        latent_encoder="tiny",
        latent_encoder_source=str(taesd_folder),
        teacher_latents=teacher_latents,
    )
    encoder = build_encoder(config)
    images = torch.rand(2, 3, 64, 64)
    assert encoder.encode_inputs(images).shape[1] == 4  # no distiller: only the Student's latents
    distiller = encoder.make_distiller(DistillConfig(maps=("us3", "us6"), head_cond_dim=32, head_blocks=1))
    x = encoder.encode_inputs(images)
    tiny, vae = encoder.latents(images), encoder.vae_latents(images)
    out = encoder.forward_inputs(x, ["a", "b"], maps=("us3", "us6"))
    if teacher_latents == "vae":
        assert x.shape[1] == 8 and torch.equal(
            out.inputs, vae
        )  # [tiny, VAE] stacked; the Teacher's is the VAE's
    else:
        assert x.shape[1] == 4 and torch.equal(out.inputs, tiny)
    student = build_encoder(config).forward_inputs(tiny, ["a", "b"], maps=("us3", "us6")).maps  # no distiller
    assert all(
        torch.allclose(out.maps[k], student[k], atol=1e-6) for k in student
    )  # the Student sees tiny z0
    loss, _ = distiller.align(out, KeyedRandom(0, 0, [0, 1]))
    assert torch.isfinite(loss)


@pytest.fixture(scope="module")
def frames_file(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("data") / "demos.hdf5"
    eps = [
        Episode(
            actions=rng.uniform(-1, 1, (12, 4)).astype(np.float32),
            images={c: rng.integers(0, 256, (12, 32, 32, 3), dtype=np.uint8) for c in ("corner", "wrist")},
            instruction="press the button",
        )
        for _ in range(3)
    ]
    write_robomimic_hdf5(path, eps, env_args={"env_name": "synthetic", "type": "test", "env_kwargs": {}})
    return str(path)


def test_distill_trains_resumes_and_its_export_reloads(frames_file, tmp_path, tiny_folder):
    from robot_dift.latent.distill import LatentDistillConfig, distill_latent_encoder
    from robot_dift.train.runner import RunConfig

    def cfg(steps, out, budget=None):
        run = RunConfig(
            out=str(out), steps=steps, save_every=2, log_every=1, tracker="none", time_budget_s=budget
        )
        return LatentDistillConfig(
            sd_source=str(tiny_folder), run=run, data=(frames_file,), width=16, batch_size=4, val_fraction=0.34,
            timing_repeats=1,
        )  # fmt: skip

    first = distill_latent_encoder(cfg(4, tmp_path / "a", budget=0.0), progress=False)  # stops after 1 step
    assert first["steps"] == 1 and first["frames"]["held_out"] == 24  # one of 3 episodes x 2 cameras x 12
    resumed = distill_latent_encoder(cfg(4, tmp_path / "a"), resume=True, progress=False)
    straight = distill_latent_encoder(cfg(4, tmp_path / "b"), progress=False)
    assert resumed["held_out"] == pytest.approx(straight["held_out"], rel=1e-5)  # resume == uninterrupted
    assert set(resumed["map_cosine"]) >= {"us3", "us6", "us8"} and -1 <= resumed["map_cosine"]["us8"] <= 1
    assert set(resumed["map_cosine"]["between_frames"]) == {"us3", "us6", "us8"}  # the scale to read it by
    assert set(resumed["encoder_cpu_ms_2_frames"]) == {"vae/fp32", "vae/bf16", "tiny/fp32", "tiny/bf16"}
    # the export reloads and gives identical latents to the job's own model
    from robot_dift.latent.distill import DistillJob

    job = DistillJob(cfg(4, tmp_path / "b"), progress=False)
    job.runner.resume()
    images = job.frames.frames[:3]
    torch.testing.assert_close(
        job.predict(np.arange(3)), TinyLatentEncoder(job.model)(images, "uint8"), atol=1e-6, rtol=1e-5
    )
    expected = TinyLatentEncoder(job.accelerator.unwrap_model(job.model))(images, "uint8")
    reloaded = TinyLatentEncoder(load_tiny_autoencoder(tmp_path / "b"))(images, "uint8")
    assert torch.equal(reloaded, expected)  # the export reloads to identical latents
    record = json.loads((tmp_path / "b" / LATENT_ENCODER_DIR / "latent_encoder.json").read_text())
    assert record["kind"] == "distilled" and record["steps"] == 4
    # and Robot-DIFT takes the run folder as its latent_encoder_source
    encoder = build_encoder(
        resolve_encoder("tiny", latent_encoder="tiny", latent_encoder_source=str(tmp_path / "b"))
    )
    assert torch.equal(encoder.encode_inputs(images.float() / 255), reloaded)


def test_distill_cli_dispatch(capsys):
    from robot_dift import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(["distill-latent-encoder", "--help"])
    assert exc.value.code == 0 and "--random-frames" in capsys.readouterr().out
    assert cli.main(["distill-latent-encoder", "--out", "x"]) == 2  # no frames
    assert "no frames" in capsys.readouterr().err


def test_stage1_with_tiny_latents_and_stage2_on_its_export(frames_file, tmp_path, taesd_folder):
    from robot_dift.train.stages import train

    run = {
        "run.steps": 2,
        "optim.batch_size": 2,
        "run.save_every": 2,
        "run.log_every": 1,
        "run.tracker": "none",
    }
    fields = {"latent_encoder": "tiny", "latent_encoder_source": str(taesd_folder)}
    cfg = resolve_train(
        "stage1", "tiny", data=(frames_file,), out=str(tmp_path / "s1"), encoder_fields=fields,
        overrides={**run, "distill.maps": ("us3", "us6", "us8")},
    )  # fmt: skip
    summary = train(cfg, progress=False)
    assert summary["feature_cache"] == "inputs" and summary["steps"] == 2
    export = tmp_path / "s1" / "backbone_ema"
    assert (export / LATENT_ENCODER_DIR / "config.json").is_file()
    cfg2 = resolve_train(
        "stage2",
        "tiny",
        data=(frames_file,),
        out=str(tmp_path / "s2"),
        encoder_source=str(export),
        overrides=run,
    )
    assert cfg2.policy.encoder.latent_encoder == "tiny"
    assert train(cfg2, progress=False)["feature_cache"] == "maps"


def test_a_grid_arm_can_ask_for_tiny_latents():
    from robot_dift.grid.spec import parse_spec

    opts = {"latent_encoder": "tiny", "latent_encoder_source": "runs/taesd", "teacher_latents": "vae"}
    arm = {"name": "rd-tiny", "encoder": "robot-dift", "stage1": "anneal", "encoder_options": opts}
    spec = {
        "name": "t",
        "preset": "tiny",
        "seeds": [0],
        "tasks": {"target": ["button-press-topdown-v3"], "pretrain": ["drawer-close-v3"]},
        "arms": [arm],
    }
    assert parse_spec(spec).arms[0].encoder_options["latent_encoder"] == "tiny"
    with pytest.raises(ValueError, match="latent_encoderr"):
        parse_spec({**spec, "arms": [{**arm, "encoder_options": {"latent_encoderr": 1}}]})


def test_the_grid_distils_a_latent_encoder_for_an_arm_without_one(frames_file, tmp_path, tiny_folder):
    from robot_dift.grid.jobs import run_latent
    from robot_dift.grid.plan import GridPlan
    from robot_dift.grid.spec import parse_spec

    arm = {
        "name": "rd-tiny",
        "encoder": "robot-dift",
        "stage1": "anneal",
        "encoder_options": {"latent_encoder": "tiny"},
    }
    raw = {
        "name": "t",
        "preset": "tiny",
        "seeds": [0],
        "tasks": {"target": ["button-press-topdown-v3"], "pretrain": ["drawer-close-v3"]},
        "data": {"image_size": 32, "pretrain_dataset": frames_file, "target_dataset": frames_file},
        "standins": {
            "sd_source": str(tiny_folder),
            "latent_steps": 1,
            "latent_budget_s": "none",
            "random_frames": 0,
        },
        "arms": [arm],
    }
    plan = GridPlan(parse_spec(raw), tmp_path / "root")
    (latent,) = [j for j in plan.jobs.values() if j.kind == "latent"]
    (stage1,) = [j for j in plan.jobs.values() if j.name.startswith("stage1/")]
    assert latent.name in stage1.deps and latent.params["sd_source"] == str(tiny_folder)
    source = stage1.params["encoder_fields"]["latent_encoder_source"]
    assert source == str(latent.out(plan.root) / LATENT_ENCODER_DIR)
    assert not latent.done(plan.root)
    run_latent(latent.params, latent.out(plan.root))  # one step, then the export
    assert latent.done(plan.root)
    encoder = build_encoder(resolve_encoder("tiny", latent_encoder="tiny", latent_encoder_source=source))
    assert encoder.encode_inputs(torch.rand(1, 3, 32, 32)).shape[1] == 4
    # an arm naming its own folder, or a spec-wide latent_source, needs no distillation
    own = {**arm, "encoder_options": {"latent_encoder": "tiny", "latent_encoder_source": source}}
    for changed in ({"arms": [own]}, {"standins": {**raw["standins"], "latent_source": source}}):
        plan = GridPlan(parse_spec({**raw, **changed}), tmp_path / "other")
        assert not [j for j in plan.jobs.values() if j.kind == "latent"]
        (stage1,) = [j for j in plan.jobs.values() if j.name.startswith("stage1/")]
        assert stage1.params["encoder_fields"]["latent_encoder_source"] == source


def test_swap_latent_encoder_into_a_trained_policy(tmp_path, taesd_folder, tiny_folder):
    """`swap-latent-encoder`: the same Student, FPN, readout and head; z0 from the tiny encoder, which the
    new policy carries in encoder/latent_encoder/; it reloads and plans; clear errors otherwise."""
    from helpers import tiny_obs, tiny_policy

    from robot_dift.cli import main
    from robot_dift.latent.swap import swap_latent_encoder
    from robot_dift.policy import load_policy

    torch.manual_seed(0)
    policy = tiny_policy(encoder_source=str(tiny_folder))
    policy.save_pretrained(tmp_path / "p")
    out = swap_latent_encoder(tmp_path / "p", taesd_folder, tmp_path / "p_tiny")
    assert (out / "encoder" / LATENT_ENCODER_DIR / "config.json").is_file()
    before, after = load_policy(tmp_path / "p"), load_policy(out)
    assert after.config.encoder.latent_encoder == "tiny" and isinstance(
        after.encoder.latents, TinyLatentEncoder
    )
    own = {k: v for k, v in before.state_dict().items() if not k.startswith("encoder.latents.")}
    new = after.state_dict()
    assert all(torch.equal(v, new[k]) for k, v in own.items())  # nothing trained changed
    obs = tiny_obs(b=1)
    actions = after.predict_action_chunk(obs, torch.Generator().manual_seed(0))
    assert actions.shape == (1, after.n_action_steps, after.action_dim) and torch.isfinite(actions).all()
    with pytest.raises(ValueError, match="already makes z0 with a tiny latent encoder"):
        swap_latent_encoder(out, taesd_folder, tmp_path / "again")
    with pytest.raises(FileExistsError, match="--overwrite"):
        swap_latent_encoder(tmp_path / "p", taesd_folder, out)
    resnet = tiny_policy("resnet18-gn", "native")
    resnet.save_pretrained(tmp_path / "r")
    with pytest.raises(ValueError, match="'resnet18-gn' has no latent encoder to swap"):
        swap_latent_encoder(tmp_path / "r", taesd_folder, tmp_path / "r_tiny")
    assert main(["swap-latent-encoder", "--policy", str(tmp_path / "nope"), "--latent-encoder", "x", "--out",
                 str(tmp_path / "o")]) == 2  # fmt: skip
