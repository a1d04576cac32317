"""Windowing with Diffusion Policy's padding (To=2, H=16, Ta=8), masks, resize, batching."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from robot_dift.constants import (
    ACTION,
    ACTION_IS_PAD,
    EPISODE_INDEX,
    FRAME_INDEX,
    OBS_IMAGES,
    OBS_IS_PAD,
    OBS_STATE,
    TASK,
)
from robot_dift.data import (
    Episode,
    WindowConfig,
    WindowedDataset,
    collate_windows,
    open_dataset,
    split_episodes,
    write_robomimic_hdf5,
)
from robot_dift.data.windows import resize_frames, window_starts

LENGTHS = (10, 20, 5)


@pytest.fixture(scope="module")
def reader(tmp_path_factory):
    eps = []
    for e, T in enumerate(LENGTHS):
        # action value encodes (episode, frame): a[t] = [100 e + t, -t]; frame pixel value = t
        actions = np.stack([100 * e + np.arange(T), -np.arange(T)], axis=1).astype(np.float32)
        images = np.broadcast_to(np.arange(T, dtype=np.uint8)[:, None, None, None], (T, 12, 16, 3)).copy()
        wrist = 255 - images
        state = np.stack([np.arange(T) * 0.5] * 3, axis=1)
        eps.append(
            Episode(
                actions=actions,
                images={"corner": images, "gripperPOV": wrist},
                instruction=f"task {e}",
                state=state,
            )
        )
    path = tmp_path_factory.mktemp("win") / "demos.hdf5"
    write_robomimic_hdf5(path, eps)
    return open_dataset(path)


def test_window_count_matches_diffusion_policy_sampler(reader):
    cfg = WindowConfig()  # To=2, H=16, Ta=8 -> starts -1 .. L-16+7
    assert window_starts(10, cfg).tolist() == [-1, 0, 1]
    assert len(window_starts(20, cfg)) == (20 - 16 + 7) - (-1) + 1  # max start - min start + 1
    assert len(window_starts(7, cfg)) == 0 and len(window_starts(8, cfg)) == 1
    ds = WindowedDataset(reader, cfg)
    assert len(ds) == 3 + 13 + 0 and ds.skipped_episodes == [2]


def test_padding_and_masks_hand_computed(reader):
    ds = WindowedDataset(reader, WindowConfig())
    first = ds[0]  # episode 0 (L=10), start -1
    assert ds.window(0) == (0, -1)
    np.testing.assert_array_equal(first[FRAME_INDEX].numpy(), [0, 0])
    np.testing.assert_array_equal(first[OBS_IS_PAD].numpy(), [True, False])
    expected = [0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 9, 9, 9]  # edge frames repeated
    np.testing.assert_array_equal(first[ACTION][:, 0].numpy(), expected)
    np.testing.assert_array_equal(first[ACTION_IS_PAD].numpy(), [True] + [False] * 10 + [True] * 5)
    # the frame pixel value is the frame index; both frames are frame 0
    assert first[OBS_IMAGES].shape == (2, 2, 3, 12, 16) and first[OBS_IMAGES].dtype == torch.uint8
    np.testing.assert_array_equal(first[OBS_IMAGES][:, 0, 0, 0, 0].numpy(), [0, 0])
    np.testing.assert_array_equal(first[OBS_IMAGES][:, 1, 0, 0, 0].numpy(), [255, 255])
    assert first[TASK] == "task 0" and first[EPISODE_INDEX].item() == 0

    last = ds[len(ds) - 1]  # episode 1 (L=20), start 20-16+7 = 11: executed actions 12..19 all real
    assert ds.window(len(ds) - 1) == (1, 11)
    np.testing.assert_array_equal(last[FRAME_INDEX].numpy(), [11, 12])
    np.testing.assert_array_equal(last[ACTION][:, 0].numpy(), [100 + min(t, 19) for t in range(11, 27)])
    pad = last[ACTION_IS_PAD].numpy()
    assert not pad[1 : 1 + 8].any() and pad[9:].all()  # To-1 .. To-1+Ta-1 are real, the rest ran past the end
    assert not last[OBS_IS_PAD].any()
    np.testing.assert_array_equal(last[OBS_IMAGES][:, 0, 0, 0, 0].numpy(), [11, 12])


def test_state_resize_in_memory_and_lazy_agree(reader):
    cfg = WindowConfig(image_size=8, use_state=True, cameras=("gripperPOV",))
    lazy = WindowedDataset(reader, cfg)
    mem = WindowedDataset(
        reader, WindowConfig(image_size=8, use_state=True, cameras=("gripperPOV",), in_memory=True)
    )
    for k in (0, 5, len(lazy) - 1):
        a, b = lazy[k], mem[k]
        assert a[OBS_IMAGES].shape == (2, 1, 3, 8, 8)
        assert a[OBS_STATE].shape == (2, 3) and a[OBS_STATE].dtype == torch.float32
        for key in a:
            if key == TASK:
                assert a[key] == b[key]
            else:
                assert torch.equal(a[key], b[key]), key
    np.testing.assert_array_equal(
        lazy[4][OBS_STATE][:, 0].numpy(), [0.0, 0.5]
    )  # episode 1, start 0: frames 0, 1
    with pytest.raises(ValueError, match="use_state=True"):
        WindowedDataset(open_dataset(reader.path, state_keys=None), WindowConfig(use_state=True))


def test_resize_is_antialiased_and_exact_on_constant_images():
    frames = np.full((2, 32, 48, 3), 77, np.uint8)
    out = resize_frames(frames, (16, 16))
    assert out.shape == (2, 3, 16, 16) and out.dtype == torch.uint8 and (out == 77).all()
    stripes = np.zeros((1, 32, 32, 3), np.uint8)
    stripes[:, :, ::2] = 255  # 1-px stripes: antialiased downsampling averages them to ~128
    small = resize_frames(stripes, (8, 8)).float()
    assert 120 < small.mean() < 135 and small.std() < 5


def test_collate_and_dataloader_workers(reader):
    ds = WindowedDataset(reader, WindowConfig(image_size=(8, 10)), episodes=[0, 1])
    loader = DataLoader(ds, batch_size=4, shuffle=False, num_workers=2, collate_fn=collate_windows)
    batches = list(loader)
    assert sum(len(b[TASK]) for b in batches) == len(ds)
    b = batches[0]
    assert b[OBS_IMAGES].shape == (4, 2, 2, 3, 8, 10)
    assert (
        b[ACTION].shape == (4, 16, 2) and b[ACTION_IS_PAD].shape == (4, 16) and b[OBS_IS_PAD].shape == (4, 2)
    )
    assert b[TASK] == ["task 0"] * 3 + ["task 1"] and b[EPISODE_INDEX].tolist() == [0, 0, 0, 1]


def test_config_validation_echoes_values(reader):
    with pytest.raises(ValueError, match=r"self.n_action_steps=16"):
        WindowConfig(n_action_steps=16)
    with pytest.raises(ValueError, match=r"self.horizon=1"):
        WindowConfig(horizon=1)
    with pytest.raises(ValueError, match=r"image_size"):
        WindowConfig(image_size=0)
    with pytest.raises(KeyError, match="unknown camera 'top'"):
        WindowedDataset(reader, WindowConfig(cameras=("top",)))
    with pytest.raises(ValueError, match="no windows"):
        WindowedDataset(reader, WindowConfig(), episodes=[2])


def test_split_episodes_is_seeded_and_disjoint():
    train, val = split_episodes(10, 0.2, seed=3)
    assert len(val) == 2 and not set(train) & set(val) and sorted(train + val) == list(range(10))
    assert split_episodes(10, 0.2, seed=3) == (train, val)
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(10, 1.0)
