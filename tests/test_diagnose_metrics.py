"""Metric functions of the diagnostics against hand-computed values."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from robot_dift.diagnose import metrics
from robot_dift.diagnose.correlate import rankdata, spearman


def test_linear_cka_hand_checks():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 16, generator=g)
    q, _ = torch.linalg.qr(torch.randn(16, 16, generator=g))  # orthogonal
    assert metrics.linear_cka(x, x) == pytest.approx(1.0, abs=1e-9)
    assert metrics.linear_cka(x, x @ q) == pytest.approx(1.0, abs=1e-9)
    assert metrics.linear_cka(x, 3.0 * x + 2.0) == pytest.approx(1.0, abs=1e-9)  # scale, shift
    noise = torch.randn(500, 16, generator=g)
    assert metrics.linear_cka(x, noise) < 0.1
    # the Gram form (n < width) agrees with the feature form
    wide_x, wide_y = torch.randn(20, 64, generator=g), torch.randn(20, 48, generator=g)
    xc, yc = wide_x - wide_x.mean(0), wide_y - wide_y.mean(0)
    by_hand = (yc.T @ xc).pow(2).sum() / ((xc.T @ xc).norm() * (yc.T @ yc).norm())
    assert metrics.linear_cka(wide_x, wide_y) == pytest.approx(float(by_hand), rel=1e-6)
    with pytest.raises(ValueError, match="same n"):
        metrics.linear_cka(x, x[:10])


def test_map_cka_is_one_for_a_map_and_its_channel_rotation():
    fmap = torch.randn(3, 8, 6, 6)
    q, _ = torch.linalg.qr(torch.randn(8, 8))
    rotated = torch.einsum("nchw,cd->ndhw", fmap, q)
    assert metrics.map_cka(fmap, rotated, 6) == pytest.approx(1.0, abs=1e-6)


def test_entropy_and_peak_to_mean():
    uniform = torch.ones(2, 4, 5)
    assert metrics.spatial_entropy(uniform) == pytest.approx(torch.full((2,), math.log(20)), abs=1e-6)
    assert metrics.peak_to_mean(uniform) == pytest.approx(torch.ones(2))
    peak = torch.zeros(1, 4, 5)
    peak[0, 1, 2] = 7.0
    assert float(metrics.spatial_entropy(peak)[0]) == pytest.approx(0.0, abs=1e-6)
    assert float(metrics.peak_to_mean(peak)[0]) == pytest.approx(20.0)
    # two equal peaks: log 2
    peak[0, 3, 4] = 7.0
    assert float(metrics.spatial_entropy(peak)[0]) == pytest.approx(math.log(2), abs=1e-6)
    energy = metrics.channel_energy(torch.tensor([[[[1.0]], [[2.0]]]]))  # (1, 2, 1, 1)
    assert float(energy) == 5.0


def test_energy_cosine_and_relative_change():
    e = torch.rand(2, 8, 8)
    assert metrics.energy_cosine(e, e, 8) == pytest.approx(torch.ones(2), abs=1e-6)
    assert metrics.energy_cosine(e, F.interpolate(e[:, None], size=16, mode="nearest")[:, 0], 8).min() > 0.9
    a = torch.ones(1, 2, 2, 2)
    b = a.clone()
    b[..., 0, 0] = 0.0  # one location of four changed completely
    assert metrics.relative_change(a, b) == pytest.approx(0.5)
    w = torch.zeros(1, 2, 2)
    w[0, 0, 0] = 1.0
    assert metrics.relative_change(a, b, w) == pytest.approx(1.0)
    assert metrics.relative_change(a, b, 1 - w) == pytest.approx(0.0)


def test_cosine_matrix_and_off_diagonal():
    a = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    m = metrics.cosine_matrix(a)
    assert m[0, 1] == pytest.approx(0.0) and m[0, 2] == pytest.approx(1 / math.sqrt(2))
    assert metrics.mean_off_diagonal(m) == pytest.approx((0 + 2 / math.sqrt(2)) * 2 / 6)


def test_sample_points_follows_the_align_corners_false_convention():
    fmap = torch.randn(2, 3, 4, 5)  # map over a 16 x 20 image (4x stride)
    up = F.interpolate(fmap, size=(16, 20), mode="bilinear", align_corners=False)
    centres = metrics.pixel_centres(range(16), 20)  # (320, 2)
    got = metrics.sample_points(fmap, centres[None].expand(2, -1, -1), (16, 20))  # (2, 320, 3)
    assert torch.allclose(got, up.permute(0, 2, 3, 1).reshape(2, -1, 3), atol=1e-5)
    # a map cell's centre in pixels is (k + 0.5) * stride: sampling there returns the cell exactly
    cell = metrics.sample_points(fmap, torch.tensor([[[2.5 * 4, 1.5 * 4]]]).expand(2, -1, -1), (16, 20))
    assert torch.allclose(cell[:, 0], fmap[:, :, 1, 2], atol=1e-6)


def test_nn_match_finds_unique_features_and_pck():
    g = torch.Generator().manual_seed(1)
    fmap = torch.randn(6, 8, 8, generator=g)  # unique random features at image resolution
    pts = torch.tensor([[0.5, 0.5], [3.5, 6.5], [7.5, 2.5]])
    query = metrics.sample_points(fmap[None], pts[None], (8, 8))[0]
    matched, score = metrics.nn_match(query, fmap, (8, 8), rows_per_chunk=3)
    assert torch.equal(matched, pts) and torch.allclose(score, torch.ones(3))
    out = metrics.pck(np.array([[0, 0], [0, 1.5], [3, 4]]), np.zeros((3, 2)))
    assert out["pck@1"] == pytest.approx(1 / 3) and out["pck@2"] == pytest.approx(2 / 3)
    assert out["pck@4"] == pytest.approx(2 / 3) and out["median_error_px"] == 1.5


def test_ridge_probe_recovers_a_linear_map_and_beats_chance():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(80, 30, generator=g)
    w = torch.randn(30, 3, generator=g)
    y = x @ w + 0.01 * torch.randn(80, 3, generator=g)
    out = metrics.ridge_probe(x[:60], y[:60], x[60:], y[60:])
    assert out["error"] < 0.1 * out["chance_error"] and out["r2"] > 0.99
    noise = metrics.ridge_probe(torch.randn(60, 30, generator=g), y[:60], x[60:], y[60:])
    assert noise["r2"] < 0.3


def test_ridge_leave_one_out_shortcut_equals_refitting():
    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(12, 40, generator=g), torch.randn(12, 2, generator=g)  # n < d: the dual form
    out = metrics.ridge_probe(x, y, x[:2], y[:2])
    keep = lambda i: [j for j in range(12) if j != i]  # noqa: E731
    brute = [
        float((metrics.ridge_predict(x[keep(i)], y[keep(i)], x[i : i + 1], out["lambda"]) - y[i]).norm())
        for i in range(12)
    ]
    assert out["loo_error"] == pytest.approx(float(np.mean(brute)), rel=1e-6)
    pred = metrics.ridge_predict(x, y, x[:2], out["lambda"])
    assert out["error"] == pytest.approx(float((pred - y[:2]).norm(dim=1).mean()), rel=1e-6)


def test_spearman_hand_case():
    assert list(rankdata([10, 20, 20, 5])) == [2.0, 3.5, 3.5, 1.0]
    metric = {"a": 0.1, "b": 0.4, "c": 0.3, "d": 0.9}
    success = {"a": 0.0, "b": 0.5, "c": 0.6, "d": 0.8, "e": 1.0}
    # ranks metric (1, 3, 2, 4), success (1, 2, 3, 4): d^2 sum 2 -> rho = 1 - 6*2 / (4*15) = 0.8
    out = spearman(metric, success)
    assert out["rho"] == pytest.approx(0.8) and out["n"] == 4 and out["ignored_arms"] == ["e"]
    # exact two-sided p: |rho| >= 0.8 for the identity and the 3 adjacent swaps, and their mirrors: 8 / 24
    assert out["p_value"] == pytest.approx(1 / 3) and out["p_method"] == "exact" and out["note"] is None
    anti = spearman(metric, {k: -v for k, v in metric.items()})
    assert anti["rho"] == pytest.approx(-1.0) and anti["p_value"] == pytest.approx(2 / 24)
    three = spearman({"a": 1, "b": 2, "c": 3}, {"a": 0.1, "b": 0.2, "c": 0.3})
    assert three["rho"] == pytest.approx(1.0) and three["p_value"] == pytest.approx(1 / 3)
    assert "meaningless" in three["note"]
    two = spearman({"a": 1, "b": 2}, {"a": 1, "b": 2})
    assert two["rho"] is None and "no correlation" in two["note"]
    tie = spearman(metric, {"a": 0.5, "b": 0.5, "c": 0.5, "d": 0.5})
    assert tie["rho"] is None and "ties on success" in tie["note"]


def test_spearman_p_value_for_many_arms_uses_the_t_approximation():
    arms = [f"a{i}" for i in range(12)]
    metric = {a: float(i) for i, a in enumerate(arms)}
    success = {a: float((i * 7) % 12) for i, a in enumerate(arms)}
    out = spearman(metric, success)
    assert out["n"] == 12 and out["p_method"] in ("t approximation", "20000 random orderings")
    assert 0 < out["p_value"] <= 1
