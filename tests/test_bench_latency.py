import dataclasses
import json
import multiprocessing as mp

import pytest

from robot_dift.bench import latency as L


def _record(model, views, dtype, ms, cpu=None):
    return {"model": model, "views": views, "dtype": dtype, "median_ms": ms, "cpu_median_ms": cpu or ms}


def test_ratios_and_savings_by_hand():
    records = [
        _record("dinov2_b14", 2, "bf16", 30.0, 20.0),
        _record("robot_dift", 2, "bf16", 68.0, 50.0),
        _record("robot_dift_full_unet", 2, "bf16", 85.0),
        _record("robot_dift_naive", 2, "bf16", 136.0, 100.0),
        _record("robot_dift", 2, "fp32", 204.0),
        _record("dift_n8", 2, "bf16", 300.0),
        _record("policy_chunk", 2, "bf16", 150.0),
        _record("policy_chunk_session", 2, "bf16", 100.0),
        _record("dinov2_b14", 2, "fp32", 40.0),
        _record("head_onnx", None, "fp32", 10.0),
        _record("robot_dift_onnx", 2, "fp32", 120.0),
    ]
    L.add_ratios(records)
    by = {(r["model"], r["dtype"]): r for r in records}
    assert by["robot_dift", "bf16"]["ratio_to_dinov2"] == pytest.approx(68 / 30, abs=1e-3)  # the paper's 2.27
    assert by["robot_dift", "bf16"]["ratio_to_dinov2_cpu"] == pytest.approx(2.5)
    assert by["robot_dift", "bf16"]["ratio_to_naive"] == pytest.approx(0.5)
    assert (
        by["dift_n8", "bf16"]["ratio_to_dinov2"] == pytest.approx(10.0)
        and by["dift_n8", "bf16"]["ratio_to_naive"] is None
    )
    assert by["robot_dift", "fp32"]["ratio_to_dinov2"] == pytest.approx(204 / 40)
    assert by["robot_dift_onnx", "fp32"]["ratio_to_dinov2"] == pytest.approx(3.0)
    assert by["head_onnx", "fp32"]["ratio_to_dinov2"] is None  # not a backbone row
    assert by["policy_chunk", "bf16"]["ratio_to_dinov2"] is None  # not a backbone row
    summary = {(s["what"], s["dtype"]): s for s in L.optimisation_summary(records)}
    assert summary["truncation after us8", "bf16"]["speedup"] == pytest.approx(1.25)
    assert summary["all three (naive -> fast path)", "bf16"]["speedup"] == pytest.approx(2.0)
    assert summary["history reuse (1 of To frames embedded)", "bf16"]["speedup"] == pytest.approx(1.5)
    assert summary["bf16 instead of fp32", "bf16"]["speedup"] == pytest.approx(3.0)


def test_best_against_best_divides_each_models_fastest_row_by_dinov2s_fastest():
    records = [
        _record("dinov2_b14", 2, "fp32", 1177.0),
        _record("dinov2_b14", 2, "bf16", 212.0),  # DINOv2's best: bf16 torch
        _record("dinov2_b14_onnx", 2, "fp32", 400.0),
        _record("robot_dift_tiny_latents", 2, "bf16", 1398.0),
        _record("robot_dift_onnx", 2, "fp32", 3142.0),  # the same model in ONNX Runtime: slower here
        _record("robot_dift", 2, "fp32", 4000.0),
        _record("head_ddim", None, "fp32", 300.0),  # no views: not a backbone comparison
    ]
    records[1]["emulated_bf16"] = True
    best = {(b["model"], b["views"]): b for b in L.best_of(records)}
    assert set(best) == {("dinov2_b14", 2), ("robot_dift_tiny_latents", 2), ("robot_dift", 2)}
    tiny = best["robot_dift_tiny_latents", 2]
    assert (tiny["best_row"], tiny["dtype"], tiny["rows_compared"]) == ("robot_dift_tiny_latents", "bf16", 2)
    assert tiny["ratio_to_dinov2_best"] == pytest.approx(1398 / 212, abs=1e-3)  # 6.6x, not 1398/1177
    assert (
        best["dinov2_b14", 2]["emulated_bf16"] is True
        and best["dinov2_b14", 2]["ratio_to_dinov2_best"] == 1.0
    )
    assert tiny["dinov2_best_row"] == "dinov2_b14 bf16"
    # an ONNX Runtime row wins when it is the fastest of its model
    records.append(_record("dinov2_b14_onnx", 1, "fp32", 90.0))
    records.append(_record("dinov2_b14", 1, "fp32", 120.0))
    records.append(_record("robot_dift_onnx", 1, "fp32", 900.0))
    best = {(b["model"], b["views"]): b for b in L.best_of(records)}
    assert (best["dinov2_b14", 1]["best_row"], best["dinov2_b14", 1]["runtime"]) == (
        "dinov2_b14_onnx",
        "onnxruntime",
    )
    assert best["robot_dift_tiny_latents", 1]["ratio_to_dinov2_best"] == pytest.approx(10.0)


def test_config_validation_and_jobs():
    with pytest.raises(ValueError, match="unknown model\\(s\\) \\['dinov3'\\]"):
        L.LatencyConfig(models=("dinov3",))
    with pytest.raises(ValueError, match="allowed: fp32, bf16, fp16"):
        L.LatencyConfig(dtypes=("int8",))
    with pytest.raises(ValueError, match="views"):
        L.LatencyConfig(views=(3,))
    config = L.LatencyConfig(
        preset="paper", dtypes=("fp32",), models=("robot_dift", "head_ddim", "dinov2_b14")
    )
    assert config.repeats == 5 and config.warmup == 1
    assert config.jobs() == [("robot_dift", "fp32"), ("dinov2", "fp32")]
    # the ONNX Runtime rows run once, in fp32, whatever torch precisions are asked for
    if L.onnx_available():
        config = L.LatencyConfig(
            dtypes=("bf16",), models=("robot_dift_tiny_latents", "robot_dift_onnx", "head_onnx")
        )
        assert config.jobs() == [("robot_dift", "bf16"), ("onnx", "fp32")]
        assert set(L.ONNX_MODELS) <= set(L.LatencyConfig().models)  # in the default rows when installed
    else:
        assert not set(L.ONNX_MODELS) & set(L.LatencyConfig().models)
        with pytest.raises(ValueError, match="need onnxruntime"):
            L.LatencyConfig(models=("robot_dift_onnx",))


def _run_worker_inline(config, family, dtype):
    recv, send = mp.Pipe(duplex=False)
    L._worker(dataclasses.asdict(config), family, dtype, send)  # in this process: no spawn cost
    return recv.recv()


def test_worker_measures_the_requested_rows_inline():
    config = L.LatencyConfig(
        preset="tiny",
        dtypes=("bf16",),
        views=(1, 2),
        repeats=1,
        warmup=0,
        models=(
            "robot_dift",
            "robot_dift_full_unet",
            "robot_dift_tiny_latents",
            "policy_chunk_session",
            "head_ddim",
        ),
        device="cpu",
    )
    result = _run_worker_inline(config, "robot_dift", "bf16")
    assert "error" not in result, result.get("error")
    rows = {(r["model"], r["views"]) for r in result["records"]}
    assert rows == {
        (m, v)
        for m in ("robot_dift", "robot_dift_full_unet", "robot_dift_tiny_latents", "policy_chunk_session")
        for v in (1, 2)
    } | {("head_ddim", None)}
    assert any("tiny latent encoder: AutoencoderTiny" in n for n in result["job"]["notes"])
    for r in result["records"]:
        assert len(r["samples_ms"]) == 1 and 0 < r["min_ms"] <= r["median_ms"] <= r["max_ms"]
        assert r["peak_mem_mb"] >= 0 and r["weights_mb"] > 0 and r["cpu_median_ms"] > 0
    two = {r["model"]: r for r in result["records"] if r["views"] == 2}
    assert two["robot_dift"]["images_per_call"] == 2 and two["robot_dift"]["image_size"] == 64
    assert result["job"]["memory_method"].startswith("VmHWM")


@pytest.mark.slow
def test_onnx_worker_rows_inline():
    pytest.importorskip("onnxruntime")
    config = L.LatencyConfig(
        preset="tiny", dtypes=("fp32",), views=(2,), repeats=1, warmup=0, models=L.ONNX_MODELS, device="cpu"
    )
    result = _run_worker_inline(config, "onnx", "fp32")
    assert "error" not in result, result.get("error")
    rows = {(r["model"], r["views"]) for r in result["records"]}
    assert rows == {
        ("robot_dift_onnx", 2),
        ("policy_chunk_onnx", 2),
        ("head_onnx", None),
        ("head_onnx_loop", None),
    }
    L.add_ratios(result["records"])
    assert all(r["ratio_to_dinov2"] is None for r in result["records"])  # no DINOv2 row in this job


def test_vit_worker_rows_and_error_reporting():
    config = L.LatencyConfig(preset="tiny", dtypes=("fp32",), views=(2,), repeats=2, warmup=0, device="cpu")
    result = _run_worker_inline(config, "dinov2", "fp32")
    (row,) = result["records"]
    assert row["model"] == "dinov2_b14" and row["views"] == 2 and row["image_size"] == L.TINY_VIT_SIZE
    with pytest.raises(ValueError, match="fp16.*CUDA"):
        _run_worker_inline(L.LatencyConfig(dtypes=("fp16",), device="cpu"), "clip", "fp16")


def test_vit_onnx_rows_inline():
    pytest.importorskip("onnxruntime")
    config = L.LatencyConfig(
        preset="tiny", dtypes=("fp32",), views=(2,), repeats=1, warmup=0,
        models=("dinov2_b14_onnx", "clip_b16_onnx"), device="cpu",
    )  # fmt: skip
    assert config.jobs() == [("vit_onnx", "fp32")]
    result = _run_worker_inline(config, "vit_onnx", "fp32")
    assert "error" not in result, result.get("error")
    assert {(r["model"], r["views"]) for r in result["records"]} == {
        ("dinov2_b14_onnx", 2),
        ("clip_b16_onnx", 2),
    }
    assert all(r["median_ms"] > 0 and r["emulated_bf16"] is False for r in result["records"])


def test_a_bf16_row_on_a_cpu_without_native_bf16_is_marked_emulated(monkeypatch):
    monkeypatch.setattr("torch.cpu._is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr("torch.cpu._is_amx_tile_supported", lambda: False)
    config = L.LatencyConfig(preset="tiny", dtypes=("bf16",), views=(1,), repeats=1, warmup=0, device="cpu")
    (row,) = _run_worker_inline(config, "dinov2", "bf16")["records"]
    assert row["dtype"] == "bf16" and row["emulated_bf16"] is True and row["cpu_capability"]
    report = {"config": {"preset": "tiny", "repeats": 1, "warmup": 0}, "environment": {"cpu": "x", "torch": "t"},
              "records": [dict(row, loadavg_1min=[0.0, 0.0], ratio_to_dinov2=None, ratio_to_naive=None,
                               description="d")],
              "summary": [], "jobs": [], "best_against_best": L.best_of([row])}  # fmt: skip
    table = L.format_table(report)
    assert "bf16*" in table and "bf16 emulated" in table


def test_robot_dift_s_rows_inline():
    config = L.LatencyConfig(
        preset="tiny", dtypes=("fp32",), views=(1,), repeats=1, warmup=0,
        models=("robot_dift_s", "robot_dift_s_maps", "robot_dift_s_tiny_latents", "robot_dift_maps"), device="cpu",
    )  # fmt: skip
    assert config.jobs() == [("robot_dift", "fp32"), ("robot_dift_s", "fp32")]
    result = _run_worker_inline(config, "robot_dift_s", "fp32")
    assert "error" not in result, result.get("error")
    rows = {r["model"]: r for r in result["records"]}
    assert set(rows) == {"robot_dift_s", "robot_dift_s_maps", "robot_dift_s_tiny_latents"}
    assert any("robot-dift-s Student" in n for n in result["job"]["notes"])
    full = _run_worker_inline(config, "robot_dift", "fp32")["records"]
    (full_maps,) = [r for r in full if r["model"] == "robot_dift_maps"]
    assert rows["robot_dift_s_maps"]["weights_mb"] < full_maps["weights_mb"]  # the small Student is smaller


def test_resume_skips_finished_jobs(tmp_path, monkeypatch):
    calls = []

    def fake_job(config, family, dtype):
        calls.append((family, dtype))
        records = [
            {
                **_record(m, v, dtype, 10.0 + len(calls)),
                **{"description": "", "peak_mem_mb": 1.0, "p90_ms": 11.0, "loadavg_1min": [1.0, 1.0]},
            }
            for m, (fam, _) in L.MODELS.items()
            if fam == family and m in config.models
            for v in config.views
        ]
        return {
            "records": records,
            "job": {
                "family": family,
                "dtype": dtype,
                "build_s": 0.0,
                "notes": [],
                "threads": 1,
                "memory_method": "fake",
            },
        }

    monkeypatch.setattr(L, "_run_job", fake_job)
    config = L.LatencyConfig(dtypes=("fp32",), views=(1,), models=("robot_dift", "dinov2_b14"), device="cpu")
    out = tmp_path / "lat.json"
    first = L.run_benchmark(config, out)
    assert calls == [("robot_dift", "fp32"), ("dinov2", "fp32")]
    partial = json.loads((tmp_path / "lat.json.partial.json").read_text())
    del partial["done"]["dinov2/fp32"]  # as if interrupted after the first job
    (tmp_path / "lat.json.partial.json").write_text(json.dumps(partial))
    second = L.run_benchmark(config, out)
    assert calls[2:] == [("dinov2", "fp32")]  # only the missing job ran again
    assert second["records"][0]["model"] == "robot_dift"
    assert second["records"][0]["median_ms"] == first["records"][0]["median_ms"]  # kept, not re-measured
    assert "robot_dift" in L.format_table(second)
    other = L.LatencyConfig(dtypes=("fp32",), views=(2,), models=("robot_dift", "dinov2_b14"), device="cpu")
    L.run_benchmark(other, out)  # another configuration: the partial file is not reused
    assert len(calls) == 5


def test_bench_cli_dispatch(capsys):
    from robot_dift import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "load", "--help"])
    assert exc.value.code == 0 and "robot-dift bench load" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "report", "--help"])
    assert exc.value.code == 0 and "--latency" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "latency", "--out", "x.json", "--models", "dinov3"])
    assert exc.value.code == 2 and "choose from robot_dift" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_tiny_run_writes_json_and_table(tmp_path, capsys):
    from robot_dift import cli

    out = tmp_path / "latency.json"
    argv = ["bench", "latency", "--out", str(out), "--dtype", "fp32", "--views", "1", "--repeats", "2"]
    assert (
        cli.main(
            [*argv, "--warmup", "0", "--threads", "1", "--models", "robot_dift,robot_dift_naive,dinov2_b14"]
        )
        == 0
    )
    report = json.loads(out.read_text())
    rows = {r["model"]: r for r in report["records"]}
    assert set(rows) == {"robot_dift", "robot_dift_naive", "dinov2_b14"}
    assert rows["robot_dift"]["ratio_to_dinov2"] == pytest.approx(
        rows["robot_dift"]["median_ms"] / rows["dinov2_b14"]["median_ms"], rel=1e-2
    )
    assert not (tmp_path / "latency.json.partial.json").exists()
    assert "x DINOv2" in capsys.readouterr().out
