"""Action statistics and the [-1, 1] min-max normaliser (golden values, degenerate dims, checkpoints)."""

import io
import json

import numpy as np
import pytest
import torch

from robot_dift.data import (
    Episode,
    FeatureStats,
    MinMaxNormalizer,
    compute_stats,
    dataset_stats,
    open_dataset,
    write_lerobot_v3,
    write_robomimic_hdf5,
)


def make_episodes():
    rng = np.random.default_rng(5)
    return [
        Episode(
            actions=rng.uniform(-3, 3, size=(T, 3)).astype(np.float32),
            images={"cam": np.zeros((T, 4, 4, 3), np.uint8)},
            instruction="x",
            state=rng.normal(size=(T, 2)).astype(np.float32),
        )
        for T in (4, 7, 3)
    ]


def test_compute_stats_matches_numpy(tmp_path):
    eps = make_episodes()
    write_robomimic_hdf5(tmp_path / "d.hdf5", eps)
    stats = compute_stats(open_dataset(tmp_path / "d.hdf5"))
    allx = np.concatenate([e.actions for e in eps]).astype(np.float64)
    np.testing.assert_allclose(stats["action"].mean, allx.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["action"].std, allx.std(0), rtol=1e-9)
    np.testing.assert_array_equal(stats["action"].min, allx.min(0))
    assert stats["action"].count == 14 and stats["state"].dim == 2
    sub = compute_stats(open_dataset(tmp_path / "d.hdf5"), episodes=[1])
    np.testing.assert_array_equal(sub["action"].max, eps[1].actions.max(0))


def test_normaliser_golden_values_and_degenerate_dim():
    norm = MinMaxNormalizer(min=[0.0, -2.0, 5.0], max=[10.0, 2.0, 5.0])  # dim 2 never changes
    x = torch.tensor([[0.0, -2.0, 5.0], [5.0, 0.0, 5.0], [10.0, 2.0, 5.0], [2.5, 1.0, 7.0]])
    y = norm.normalize(x)
    expected = torch.tensor([[-1.0, -1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [-0.5, 0.5, 0.0]])
    torch.testing.assert_close(y, expected)
    back = norm.unnormalize(torch.tensor([[-1.0, 1.0, 0.7], [0.5, -0.5, -1.0]]))
    torch.testing.assert_close(back, torch.tensor([[0.0, 2.0, 5.0], [7.5, -1.0, 5.0]]))  # constant dim -> 5
    torch.testing.assert_close(norm.unnormalize(norm(x[:3])), x[:3])
    assert norm.normalize(torch.zeros(2, 16, 3)).shape == (2, 16, 3)  # (B, H, Da)
    with pytest.raises(ValueError, match=r"expected last dim 3, got shape \(2, 4\)"):
        norm.normalize(torch.zeros(2, 4))


def test_normaliser_state_dict_roundtrip_in_a_checkpoint():
    norm = MinMaxNormalizer(min=[-1.0, 0.0], max=[3.0, 0.5], eps=1e-4)
    buf = io.BytesIO()
    torch.save({"action_normalizer": norm.state_dict()}, buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)["action_normalizer"]
    assert set(sd) == {"min", "max", "eps"}
    again = MinMaxNormalizer.from_state_dict(sd)
    x = torch.randn(5, 2)
    torch.testing.assert_close(again(x), norm(x))
    fresh = MinMaxNormalizer(min=[0.0, 0.0], max=[1.0, 1.0])
    fresh.load_state_dict(sd)
    torch.testing.assert_close(fresh(x), norm(x))
    with pytest.raises(KeyError, match="lacks 'eps'"):
        MinMaxNormalizer.from_state_dict({"min": sd["min"], "max": sd["max"]})


def test_normaliser_rejects_bad_ranges():
    with pytest.raises(ValueError, match=r"max < min in dims \[1\]"):
        MinMaxNormalizer(min=[0.0, 1.0], max=[1.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        MinMaxNormalizer(min=[0.0, float("nan")], max=[1.0, 1.0])
    with pytest.raises(ValueError, match="differ in shape"):
        MinMaxNormalizer(min=[0.0], max=[1.0, 1.0])


def test_dataset_stats_prefers_lerobot_stats_json(tmp_path):
    eps = make_episodes()
    root = tmp_path / "lr"
    write_lerobot_v3(root, eps, fps=10)
    stats_path = root / "meta/stats.json"
    raw = json.loads(stats_path.read_text())
    raw["action"]["max"] = [9.0, 9.0, 9.0]  # a marker only stats.json can provide
    stats_path.write_text(json.dumps(raw))
    reader = open_dataset(root)
    assert dataset_stats(reader)["action"].max.tolist() == [9.0, 9.0, 9.0]
    computed = dataset_stats(reader, use_precomputed=False)["action"]
    np.testing.assert_allclose(computed.max, np.concatenate([e.actions for e in eps]).max(0), rtol=1e-6)
    subset = dataset_stats(reader, episodes=[0])["action"]  # stats.json does not describe a subset
    np.testing.assert_allclose(subset.max, eps[0].actions.max(0), rtol=1e-6)
    norm = MinMaxNormalizer.from_stats(FeatureStats.from_dict(subset.to_dict()))
    assert norm.dim == 3
