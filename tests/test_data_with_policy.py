"""Windows and cached VAE latents feed the real tiny Robot-DIFT policy (integration, slow)."""

import numpy as np
import pytest
import torch

from robot_dift.constants import OBS_IMAGES, OBS_LATENTS
from robot_dift.data import (
    Episode,
    FrameFeatureCache,
    WindowConfig,
    WindowedDataset,
    collate_windows,
    dataset_stats,
    model_fingerprint,
    open_dataset,
    write_robomimic_hdf5,
)

pytestmark = pytest.mark.slow


def test_windows_and_latent_cache_drive_compute_loss(tmp_path):
    from helpers import tiny_policy

    policy = tiny_policy()
    S = policy.image_size
    rng = np.random.default_rng(0)
    eps = [
        Episode(
            actions=rng.uniform(-1, 1, (12, 4)).astype(np.float32),
            images={
                c: rng.integers(0, 256, (12, 2 * S, 2 * S, 3), dtype=np.uint8) for c in policy.camera_names
            },
            instruction="push the button",
        )
        for _ in range(2)
    ]
    write_robomimic_hdf5(tmp_path / "d.hdf5", eps)
    reader = open_dataset(tmp_path / "d.hdf5")
    stats = dataset_stats(reader)["action"]
    policy.set_normalization(stats.min, stats.max)

    cfg = WindowConfig(cameras=policy.camera_names, image_size=S, in_memory=True)
    images = collate_windows([WindowedDataset(reader, cfg)[k] for k in (0, 7)])
    loss, _ = policy.compute_loss(images)
    assert torch.isfinite(loss)

    # latents depend on the VAE and the image size only: fingerprint the VAE, not the trained Student
    def encode(frames):  # (n, h, w, 3) uint8 as read -> (n, c, h', w'), resized like the windows
        from robot_dift.data.windows import resize_frames

        return policy.encode_inputs(resize_frames(frames, (S, S)))

    cache = FrameFeatureCache(
        tmp_path / "cache", reader.fingerprint, model_fingerprint(policy.encoder.latents), {"size": S}
    )
    cache.build(reader, encode, cameras=policy.camera_names, progress=False)
    latent_ds = WindowedDataset(reader, WindowConfig(cameras=policy.camera_names), feature_cache=cache)
    latents = collate_windows([latent_ds[k] for k in (0, 7)])
    with torch.no_grad():
        direct = policy.encode_inputs(images[OBS_IMAGES])  # (B, To, V, c, h', w')
    torch.testing.assert_close(latents[OBS_LATENTS], direct, atol=1e-4, rtol=1e-4)
    assert torch.isfinite(policy.compute_loss(latents)[0])
