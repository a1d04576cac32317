"""The server load benchmark: batched vs unbatched side by side, a real tiny policy, JSON + table."""

import json

import pytest

from robot_dift.bench import server_load


def test_dummy_run_compares_batched_with_unbatched(tmp_path, capsys):
    out = tmp_path / "load.json"
    argv = [
        "--out",
        str(out),
        "--policy",
        "dummy",
        "--clients",
        "1,3",
        "--requests",
        "6",
        "--warmup",
        "1",
        "--rounds",
        "2",
    ]
    assert server_load.main([*argv, "--compute-ms", "25", "--image-size", "16", "--no-progress"]) == 0
    report = json.loads(out.read_text())
    assert report["config"]["rounds"] == 2
    assert report["command"].endswith("--compute-ms 25 --image-size 16 --no-progress")
    unbatched, batched = report["runs"]["unbatched"]["results"], report["runs"]["batched"]["results"]
    for r in unbatched:
        assert r["requests"] == 6 * r["clients"] and r["batch_size_mean"] == 1
        assert 0 < r["throughput_rps"] <= r["one_forward_bound_rps"] * 1.05  # one request per forward
        lat = r["latency_ms"]
        assert 25 <= lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
        assert len(r["loadavg_1min"]) == 2
    assert unbatched[1]["server_queue_ms_p50"] > 20  # three robots wait for each other's forwards
    assert batched[1]["batch_size_mean"] > 2  # ... or share them
    three = report["comparison"][1]
    assert three["clients"] == 3 and three["rps_ratio"] > 1.5 and three["p50_ratio"] < 0.7
    assert report["p50_vs_one_client"]["batched"]["3"] < 2
    assert len(report["machine"]["loadavg_before"]) == 3
    table = capsys.readouterr().out
    assert "batched / unbatched" in table and "p99 ms" in table and "req/s" in table


def test_tiny_policy_is_served_through_the_deployed_path(tmp_path):
    out = tmp_path / "load.json"
    argv = [
        "--out",
        str(out),
        "--clients",
        "1,2",
        "--requests",
        "2",
        "--warmup",
        "1",
        "--batched-only",
        "--rounds",
        "1",
    ]
    assert server_load.main([*argv, "--no-progress"]) == 0
    report = json.loads(out.read_text())
    assert report["policy"]["policy_name"] == "Robot-DIFT" and report["policy"]["image_size"] == 64
    assert list(report["runs"]) == ["batched"] and report["comparison"] == []
    assert all(r["server_infer_ms_p50"] > 0 for r in report["runs"]["batched"]["results"])


@pytest.mark.parametrize(
    "bad", [{"clients": ()}, {"clients": (0,)}, {"compute_ms": -1}, {"cost_kind": "gpu"}, {"max_batch": 0}]
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        server_load.ServerLoadConfig(**bad)
