"""Every diagnostic kind end to end on a tiny config, the self-match invariant, and the command line."""

import json

import numpy as np
import pytest
import torch
from helpers import tiny_policy

from robot_dift.diagnose import KINDS, kind_functions
from robot_dift.diagnose.config import DiagnoseConfig, json_ready
from robot_dift.diagnose.correspondence import FramePair, match_pair
from robot_dift.diagnose.features import EncoderSource, PixelSource, PolicySource, RandomSource
from robot_dift.diagnose.groundtruth import Scene
from robot_dift.encoders import build_encoder

TINY = dict(
    tasks=("button-press-v3",),
    size=64,
    episodes=(0, 1),
    points=16,
    sensitivity_points=4,
    demo_steps=12,
    time_stride=2,
    time_pairs=1,
    grid=8,
    perturb_mm=(5.0,),
    perturb_deg=(2.0,),
    probe_samples=8,
    probe_grid=2,
)


@pytest.fixture(scope="module")
def sources(tiny_folder):
    from robot_dift.presets import resolve_encoder

    torch.manual_seed(0)
    policy = tiny_policy().eval()
    stage1 = tiny_policy().eval()  # stands in for a Stage I export: encoder + S2-FPN
    dift = build_encoder(resolve_encoder("tiny", "dift", str(tiny_folder)))
    return [
        PixelSource(),
        RandomSource(),
        EncoderSource(stage1.encoder, stage1.fpn, "tiny-backbone"),
        EncoderSource(dift, None, "tiny-dift"),
        PolicySource(policy, "tiny-policy"),
    ]


@pytest.mark.parametrize("kind", list(KINDS))
def test_kind_runs_end_to_end(kind, sources, tmp_path):
    run, plot, headline = kind_functions(kind)
    result = run(sources, DiagnoseConfig(**TINY))
    data = json.loads(json.dumps(json_ready(result)))  # JSON-serialisable, no NaN
    assert data["kind"] == kind and data["config"]["size"] == 64
    assert set(data["encoders"]) == {s.name for s in sources}
    for src in sources:
        entry = data["encoders"][src.name]
        if kind == "attention" and not src.has_attention:
            assert any("no language-readout attention" in n for n in entry["notes"])
            continue
        if kind == "cka" and not src.has_fused:  # within-encoder CKA is fused vs raw
            assert any("no fused map" in n for n in entry["notes"])
            continue
        assert entry["maps"], (kind, src.name)
        for name in entry["maps"]:
            assert isinstance(entry["maps"][name], dict)
        present = [k for k in headline if k in entry]
        assert present, (kind, src.name, sorted(entry))
        assert all(v is None or np.isfinite(v) for k, v in entry.items() if k in headline)
    plot(result, tmp_path / f"{kind}.png")
    assert (tmp_path / f"{kind}.png").stat().st_size > 5000


def test_caption_and_spatial_readings(sources):
    cfg = DiagnoseConfig(**TINY)
    cap = kind_functions("caption")[0](sources, cfg)["encoders"]
    assert cap["pixels"]["rel_change_wrong"] == 0.0 and cap["random"]["cka_empty"] == pytest.approx(1.0)
    assert cap["tiny-backbone"]["rel_change_wrong"] > 0  # the U-Net reads the caption
    assert "action_rel_change_wrong" in cap["tiny-policy"] and "action_rel_change_wrong" not in cap["pixels"]
    assert any("predicts no actions" in n for n in cap["pixels"]["notes"])
    cka = kind_functions("cka")[0](sources, cfg)
    assert (
        0
        < cka["encoders"]["random"]["cka_to_fused_min"]
        <= cka["encoders"]["random"]["cka_to_fused_max"]
        <= 1
    )
    assert set(cka["pairs"]) >= {"pixels|random", "tiny-backbone|tiny-policy"}


def test_matching_a_frame_against_itself(sources):
    """At pixel-centre query points the true pixel always reaches the best cosine (1.0), for every
    source; where features are unique (random net, tiny backbone) that makes PCK@1 exactly 1.
    Raw RGB is not unique (many pixels share a colour): its self-match PCK is < 1 by ties alone.
    Raw DIFT is a self-match only under shared noise; with per-image draws the frame differs from itself."""
    with Scene("peg-insert-side-v3", size=64) as scene:
        frame = scene.render("corner")
        pts = scene.sample_visible("corner", 16, seed=0)
        centres = np.floor(scene.project("corner", scene.world(pts))) + 0.5
    pair = FramePair("self", "peg", frame, frame, centres, centres, np.ones(len(centres), bool), {})
    from robot_dift.diagnose import metrics

    for src in sources:
        if src.stochastic:
            src.set_noise(0, "per-image")
            noisy = src(np.stack([frame, frame]), ["insert the peg"] * 2)[src.primary]
            assert not torch.allclose(noisy[0], noisy[1], atol=1e-3)
            src.set_noise(0, "shared")
        maps = src(np.stack([frame, frame]), ["insert the peg"] * 2)
        src.set_noise(0, "per-image")
        matched = match_pair(maps, 0, 1, pair)
        for name, fmap in maps.items():
            h, w = frame.shape[:2]
            q = metrics.sample_points(fmap[:1], centres[None], (h, w))[0]
            _, best = metrics.nn_match(q, fmap[1], (h, w))
            assert torch.allclose(best, torch.ones_like(best), atol=1e-4), (src.name, name)
            if src.name != "pixels" or name == "patch5":
                # unique features: the match is the pixel itself (patch5 on this object too)
                assert metrics.pck(matched[name], centres)["pck@1"] == 1.0, (src.name, name)


CLI_TINY = ["--tasks", "button-press-v3", "--size", "48", "--episodes", "0,1", "--points", "8",
            "--probe-samples", "8", "--perturb-mm", "5", "--perturb-deg", "2", "--demo-steps", "6",
            "--pairs", "moved,camera", "--grid", "4"]  # fmt: skip


def test_cli_writes_json_png_and_the_summary_reads_them(tmp_path):
    from robot_dift.cli import main
    from robot_dift.diagnose.cli import summary_markdown

    out = tmp_path / "diag"
    assert (
        main(["diagnose", "correspondence", "--encoders", "pixels,random", *CLI_TINY, "--out", str(out)]) == 0
    )
    data = json.loads((out / "correspondence.json").read_text())
    assert data["kind"] == "correspondence" and data["config"]["tasks"] == ["button-press-v3"]
    assert (
        data["config"]["extra"]["encoders"] == ["pixels", "random"] and (out / "correspondence.png").is_file()
    )
    for name in ("pixels", "random"):
        assert {"pck@1", "pck@2", "pck@4"} <= set(data["encoders"][name])
    assert data["ground_truth"]["button-press-v3"]["scene"]["layout_seed"] > 0
    summary = summary_markdown({"correspondence": data})
    assert (
        "## correspondence" in summary and "| pixels | patch5 |" in summary and "visible in both" in summary
    )


@pytest.mark.slow
def test_cli_all_writes_every_kind_and_a_summary(tmp_path):
    from robot_dift.cli import main

    out = tmp_path / "diag"
    assert main(["diagnose", "all", "--encoders", "pixels,random", *CLI_TINY, "--out", str(out)]) == 0
    for kind in KINDS:
        data = json.loads((out / f"{kind}.json").read_text())
        assert data["kind"] == kind and (out / f"{kind}.png").is_file()
    summary = (out / "summary.md").read_text()
    assert "## perturbation" in summary and "px per mm" in summary


def test_cli_errors_name_the_bad_input(tmp_path, capsys):
    from robot_dift.cli import main

    assert main(["diagnose", "cka", "--tasks", "no-such-task-v3", "--out", str(tmp_path)]) == 2
    assert "no-such-task-v3" in capsys.readouterr().err
    assert main(["diagnose", "cka", "--camera", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown camera 'nope'" in capsys.readouterr().err
    assert main(["diagnose", "cka", "--encoders", "dino", "--out", str(tmp_path)]) == 2
    assert "unknown feature source 'dino'" in capsys.readouterr().err


def test_cli_always_adds_the_reference_rows():
    from robot_dift.diagnose.cli import with_references

    assert with_references(["policy:/x"]) == ["pixels", "random", "policy:/x"]
    assert with_references(["random:3", "pixels"]) == ["random:3", "pixels"]
