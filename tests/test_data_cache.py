"""Feature caches: keyed by dataset, model and preprocessing; each frame encoded once; resumable."""

import numpy as np
import pytest
import torch
from torch import nn

from robot_dift.constants import OBS_IMAGES, OBS_LATENTS
from robot_dift.data import (
    DatasetFormatError,
    Episode,
    FrameFeatureCache,
    TextEmbeddingCache,
    WindowConfig,
    WindowedDataset,
    model_fingerprint,
    open_dataset,
    write_robomimic_hdf5,
)


class TinyEncoder(nn.Module):
    """Stand-in for a VAE encoder: (n, 3, 16, 16) -> (n, 4, 4, 4), counting the frames it sees."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, kernel_size=4, stride=4)
        self.register_buffer("scale", torch.tensor(0.18215))
        self.frames_seen = 0

    def encode(self, frames: np.ndarray) -> torch.Tensor:  # (n, h, w, 3) uint8
        self.frames_seen += len(frames)
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 127.5 - 1  # (n, 3, h, w)
        return self.conv(x) * self.scale  # (n, 4, 4, 4)


@pytest.fixture
def reader(tmp_path):
    rng = np.random.default_rng(0)
    eps = [
        Episode(
            actions=np.zeros((T, 2), np.float32),
            images={
                c: rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8) for c in ("corner", "gripperPOV")
            },
            instruction=f"task {e}",
        )
        for e, T in enumerate((9, 12))
    ]
    write_robomimic_hdf5(tmp_path / "demos.hdf5", eps)
    return open_dataset(tmp_path / "demos.hdf5")


def test_model_fingerprint_sees_one_weight_dtype_and_config():
    torch.manual_seed(0)
    a = TinyEncoder()
    b = TinyEncoder()
    b.load_state_dict(a.state_dict())
    assert model_fingerprint(a) == model_fingerprint(b)
    with torch.no_grad():
        b.conv.weight[0, 0, 0, 0] += 1e-6
    assert model_fingerprint(a) != model_fingerprint(b)
    c = TinyEncoder()
    c.load_state_dict(a.state_dict())
    c.scale.fill_(1.0)  # buffers count too
    assert model_fingerprint(a) != model_fingerprint(c)
    d = TinyEncoder()
    d.load_state_dict(a.state_dict())
    assert model_fingerprint(a) != model_fingerprint(d.to(torch.bfloat16))  # same values, other dtype
    assert model_fingerprint(b, extra={"scaling_factor": 1}) != model_fingerprint(
        b, extra={"scaling_factor": 2}
    )


def test_diffusers_config_is_hashed_but_not_its_path():
    from diffusers import AutoencoderKL

    kw = dict(block_out_channels=(8,), down_block_types=("DownEncoderBlock2D",), up_block_types=("UpDecoderBlock2D",),
              latent_channels=4, norm_num_groups=4, layers_per_block=1, sample_size=16)  # fmt: skip
    torch.manual_seed(0)
    vae = AutoencoderKL(**kw)
    torch.manual_seed(0)
    same = AutoencoderKL(**kw)
    same.register_to_config(_name_or_path="/elsewhere/vae")
    assert model_fingerprint(vae) == model_fingerprint(same)
    torch.manual_seed(0)
    other = AutoencoderKL(**kw, scaling_factor=0.5)  # same weights, different config
    assert model_fingerprint(vae) != model_fingerprint(other)


def test_build_encodes_each_frame_once_and_resumes(reader, tmp_path):
    enc = TinyEncoder()
    cache = FrameFeatureCache.for_reader(tmp_path / "cache", reader, enc, {"image_size": 16})
    n = cache.build(reader, enc.encode, batch_size=5, progress=False)
    assert n == enc.frames_seen == 2 * (9 + 12)
    assert (
        cache.build(reader, enc.encode, progress=False) == 0 and enc.frames_seen == 42
    )  # nothing re-encoded
    assert (cache.directory / "manifest.json").is_file()
    got = cache.get("gripperPOV", 1, [11, 0, 0])
    with torch.no_grad():
        want = enc.encode(reader.read_images(1, "gripperPOV", [11, 0, 0]))
    torch.testing.assert_close(got, want)
    assert got.shape == (3, 4, 4, 4)

    # an interrupted build: one episode file lost -> only that episode is encoded again
    cache.path("corner", 0).unlink()
    enc.frames_seen = 0
    fresh = FrameFeatureCache.for_reader(tmp_path / "cache", reader, enc, {"image_size": 16})
    assert fresh.directory == cache.directory
    assert fresh.build(reader, enc.encode, progress=False) == 9 == enc.frames_seen


def test_key_changes_with_weight_preprocess_and_dataset(reader, tmp_path):
    enc = TinyEncoder()
    root = tmp_path / "cache"
    cache = FrameFeatureCache.for_reader(root, reader, enc, {"image_size": 16})
    cache.build(reader, enc.encode, cameras=["corner"], progress=False)
    assert cache.missing(reader, ["corner"]) == []
    with torch.no_grad():
        enc.conv.bias[0] += 0.01  # one changed weight
    changed = FrameFeatureCache.for_reader(root, reader, enc, {"image_size": 16})
    assert changed.directory != cache.directory
    assert changed.missing(reader, ["corner"]) == [("corner", 0), ("corner", 1)]
    other_pre = FrameFeatureCache(root, reader.fingerprint, cache.model_fingerprint, {"image_size": 32})
    assert other_pre.directory != cache.directory
    flipped = open_dataset(reader.path, flip="rotate180")  # another dataset view -> another key
    assert (
        FrameFeatureCache(root, flipped.fingerprint, cache.model_fingerprint, {"image_size": 16}).directory
        != cache.directory
    )
    with pytest.raises(ValueError, match="keyed to dataset"):
        cache.build(flipped, enc.encode, progress=False)


def test_corrupt_cache_file_fails_on_read_and_is_rebuilt(reader, tmp_path):
    enc = TinyEncoder()
    cache = FrameFeatureCache.for_reader(tmp_path / "c", reader, enc, {})
    cache.build(reader, enc.encode, cameras=["corner"], progress=False)
    path = cache.path("corner", 1)
    path.write_bytes(path.read_bytes()[:50])
    fresh = FrameFeatureCache.for_reader(tmp_path / "c", reader, enc, {})
    with pytest.raises(DatasetFormatError, match=rf"{path}: unreadable cache file"):
        fresh.get("corner", 1, [0])
    with pytest.warns(UserWarning, match="re-encoded"):
        assert fresh.build(reader, enc.encode, cameras=["corner"], progress=False) == 12
    assert fresh.get("corner", 1, [0]).shape == (1, 4, 4, 4)
    with pytest.raises(KeyError, match="not cached"):
        fresh.get("gripperPOV", 0, [0])


def test_windowed_dataset_yields_cached_latents(reader, tmp_path):
    enc = TinyEncoder()
    cache = FrameFeatureCache.for_reader(tmp_path / "c", reader, enc, {"image_size": 16})
    cfg = WindowConfig(n_obs_steps=2, horizon=8, n_action_steps=4)
    with pytest.raises(ValueError, match="lacks 4 \\(camera, episode\\) entries"):
        WindowedDataset(reader, cfg, feature_cache=cache)
    cache.build(reader, enc.encode, progress=False)
    ds = WindowedDataset(reader, cfg, feature_cache=cache)
    item = ds[5]
    assert OBS_IMAGES not in item and item[OBS_LATENTS].shape == (2, 2, 4, 4, 4)  # (To, V, c, h, w)
    e = item["episode_index"].item()
    frames = item["frame_index"].numpy()
    with torch.no_grad():
        want = enc.encode(reader.read_images(e, "gripperPOV", frames))
    torch.testing.assert_close(item[OBS_LATENTS][:, 1], want)
    mem = WindowedDataset(
        reader, WindowConfig(n_obs_steps=2, horizon=8, n_action_steps=4, in_memory=True), feature_cache=cache
    )
    torch.testing.assert_close(mem[5][OBS_LATENTS], item[OBS_LATENTS])


def test_dict_features_for_student_maps(reader, tmp_path):
    def maps(frames):
        x = torch.from_numpy(frames).float().mean(-1)  # (n, 16, 16)
        return {"us3": x[:, None, ::4, ::4], "us6": x[:, None, ::2, ::2]}

    cache = FrameFeatureCache(tmp_path / "c", reader.fingerprint, "student-v0", {"maps": ["us3", "us6"]})
    cache.build(reader, maps, cameras=["corner"], progress=False)
    got = cache.get("corner", 0, [2, 3])
    assert (
        set(got) == {"us3", "us6"} and got["us3"].shape == (2, 1, 4, 4) and got["us6"].shape == (2, 1, 8, 8)
    )
    with pytest.raises(ValueError, match="leading dim 3"):
        FrameFeatureCache(tmp_path / "d", reader.fingerprint, "m", {}).build(
            reader, lambda f: torch.zeros(1, 2), cameras=["corner"], batch_size=3, progress=False
        )


def test_text_embedding_cache(tmp_path):
    calls = []

    def encode(texts):
        calls.append(list(texts))
        return torch.stack([torch.full((77, 8), float(len(t))) for t in texts])  # (n, 77, 8)

    cache = TextEmbeddingCache(tmp_path, "clip-abc", {"max_length": 77})
    assert cache.build(["open drawer", "press button", "open drawer"], encode, batch_size=1) == 2
    assert calls == [["open drawer"], ["press button"]]
    assert cache.build(["press button"], encode) == 0 and len(calls) == 2
    batch = TextEmbeddingCache(tmp_path, "clip-abc", {"max_length": 77}).get_batch(
        ["press button", "open drawer"]
    )
    assert batch.shape == (2, 77, 8) and batch[0, 0, 0] == len("press button")
    other = TextEmbeddingCache(tmp_path, "clip-def", {"max_length": 77})
    assert other.directory != cache.directory and "open drawer" not in other
    with pytest.raises(KeyError, match="not in text cache"):
        other.get("open drawer")
