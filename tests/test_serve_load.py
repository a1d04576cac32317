"""The server load benchmark: a tiny run writes JSON + table, and respects the one-forward bound."""

import json

import pytest

from robot_dift.bench import server_load


def test_server_load_tiny_run(tmp_path, capsys):
    out = tmp_path / "load.json"
    argv = ["--out", str(out), "--clients", "1,3", "--requests", "6", "--warmup", "1", "--compute-ms", "25"]
    assert server_load.main([*argv, "--image-size", "16", "--no-progress"]) == 0
    report = json.loads(out.read_text())
    assert [r["clients"] for r in report["results"]] == [1, 3]
    for r in report["results"]:
        assert r["requests"] == 6 * r["clients"]
        assert r["bound_rps"] == pytest.approx(40.0)
        assert 0 < r["throughput_rps"] <= r["bound_rps"] * 1.05  # one forward at a time
        lat = r["latency_ms"]
        assert 25 <= lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    one, three = report["results"]
    assert three["server_queue_ms_p50"] > 20  # three robots wait for each other's forwards
    assert three["latency_ms"]["p50"] > 2 * one["latency_ms"]["p50"]
    table = capsys.readouterr().out
    assert "req/s" in table and "p99 ms" in table


@pytest.mark.parametrize(
    "bad", [{"clients": ()}, {"clients": (0,)}, {"compute_ms": -1}, {"cost_kind": "gpu"}]
)
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        server_load.ServerLoadConfig(**bad)
