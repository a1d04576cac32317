"""robomimic HDF5 reader: our layout, LIBERO and RoboCasa variants, options and error messages."""

import json
import pickle

import h5py
import numpy as np
import pytest

from robot_dift.data import (
    DatasetFormatError,
    Episode,
    RobomimicHDF5Reader,
    open_dataset,
    write_robomimic_hdf5,
)


def frames(T, h=8, w=10, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(T, h, w, 3), dtype=np.uint8)


def episodes(lengths=(5, 9, 7)):
    rng = np.random.default_rng(1)
    return [
        Episode(
            actions=rng.normal(size=(T, 4)).astype(np.float32),
            images={"corner": frames(T, seed=10 + i), "gripperPOV": frames(T, seed=20 + i)},
            instruction=f"press the button {i}",
            state=rng.normal(size=(T, 4)).astype(np.float32),
        )
        for i, T in enumerate(lengths)
    ]


@pytest.fixture
def ours(tmp_path):
    eps = episodes()
    path = tmp_path / "demos.hdf5"
    env_args = {"env_name": "button-press-v3", "type": "metaworld", "env_kwargs": {"image_size": 8}}
    write_robomimic_hdf5(path, eps, env_args=env_args, filter_keys={"train": [0, 2], "valid": [1]})
    return path, eps


def test_roundtrip_our_layout(ours):
    path, eps = ours
    r = open_dataset(path)
    assert isinstance(r, RobomimicHDF5Reader)
    assert r.num_episodes == 3 and r.camera_keys == ("corner", "gripperPOV")
    assert r.action_dim == 4 and r.state_dim == 4  # robot0_proprio picked up by state_keys="auto"
    assert r.image_shape("corner") == (8, 10)
    assert r.env_args["env_name"] == "button-press-v3"
    for i, ep in enumerate(eps):
        assert r.episode_length(i) == ep.length
        assert r.instruction(i) == ep.instruction
        np.testing.assert_array_equal(r.read_actions(i), ep.actions)
        np.testing.assert_array_equal(r.read_state(i), ep.state)
        np.testing.assert_array_equal(r.read_images(i, "corner"), ep.images["corner"])
    # repeated, unsorted indices come back in the requested order
    np.testing.assert_array_equal(
        r.read_images(1, "gripperPOV", [4, 0, 0, 8]), eps[1].images["gripperPOV"][[4, 0, 0, 8]]
    )
    with pytest.raises(IndexError, match="out of range"):
        r.read_images(0, "corner", [5])
    with pytest.raises(KeyError, match="unknown camera 'wrist'"):
        r.read_images(0, "wrist")
    with pytest.raises(IndexError, match="episode 3 out of range"):
        r.read_actions(3)


def test_filter_key_and_numeric_order(ours, tmp_path):
    path, eps = ours
    r = open_dataset(path, filter_key="train")
    assert r.demo_names == ("demo_0", "demo_2")
    np.testing.assert_array_equal(r.read_actions(1), eps[2].actions)
    with pytest.raises(
        DatasetFormatError, match=r"filter key 'test' not found; available filter keys: \['train', 'valid'\]"
    ):
        open_dataset(path, filter_key="test")

    # demo_2 before demo_10 (numeric, not lexicographic), stray groups ignored
    p = tmp_path / "order.hdf5"
    with h5py.File(p, "w") as f:
        for n in (10, 2, 1):
            g = f.create_group(f"data/demo_{n}")
            g.create_dataset("actions", data=np.full((3, 2), n, np.float32))
            g.create_dataset("obs/agentview_image", data=np.zeros((3, 4, 4, 3), np.uint8))
            g.attrs["instruction"] = f"demo {n}"
        f.create_group("data/not_a_demo")
    r = open_dataset(p)
    assert r.demo_names == ("demo_1", "demo_2", "demo_10")
    assert [r.read_actions(i)[0, 0] for i in range(3)] == [1, 2, 10]
    assert r.state_dim is None and r.camera_keys == ("agentview",)


def _libero_like(path, T=4):
    """LIBERO stores agentview_rgb / eye_in_hand_rgb, the language in problem_info, frames upside down."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": "put the bowl on the plate"})
        data.attrs["env_args"] = json.dumps(
            {"env_name": "libero", "env_kwargs": {"camera_names": ["agentview", "robot0_eye_in_hand"]}}
        )
        g = data.create_group("demo_0")
        g.create_dataset("actions", data=np.zeros((T, 7), np.float32))
        g.create_dataset("obs/agentview_rgb", data=frames(T, seed=3))
        g.create_dataset("obs/eye_in_hand_rgb", data=frames(T, seed=4))
        g.create_dataset("obs/ee_states", data=np.ones((T, 6), np.float64))
        g.create_dataset("obs/gripper_states", data=np.zeros((T, 2)))
        g.attrs["num_samples"] = T


def test_libero_layout_cameras_flip_state(tmp_path):
    p = tmp_path / "libero.hdf5"
    _libero_like(p)
    # the generic reader on LIBERO's layout (open_dataset's probe picks LiberoHDF5Reader: test_libero_unit.py)
    r = open_dataset(p, format="robomimic-hdf5")
    # env_args names cameras the file does not store -> every image obs key, suffix stripped
    assert r.camera_keys == ("agentview", "eye_in_hand")
    assert r.instruction(0) == "put the bowl on the plate"
    assert r.state_dim is None
    raw = r.read_images(0, "agentview")
    flipped = open_dataset(p, format="robomimic-hdf5", flip="rotate180").read_images(0, "agentview")
    np.testing.assert_array_equal(flipped, raw[:, ::-1, ::-1])
    np.testing.assert_array_equal(
        open_dataset(p, format="robomimic-hdf5", flip="vertical").read_images(0, "agentview", [1])[0],
        raw[1, ::-1],
    )

    mapped = open_dataset(
        p,
        cameras={"third": "agentview_rgb", "wrist": "eye_in_hand_rgb"},
        state_keys=("ee_states", "gripper_states"),
    )
    assert mapped.camera_keys == ("third", "wrist") and mapped.state_dim == 8
    assert mapped.read_state(0).dtype == np.float32 and mapped.read_state(0).shape == (4, 8)
    assert open_dataset(p, format="robomimic-hdf5", cameras=["eye_in_hand"]).camera_obs_keys == {
        "eye_in_hand": "eye_in_hand_rgb"
    }
    assert open_dataset(p, format="robomimic-hdf5", instruction="override").instruction(0) == "override"
    assert (
        len(
            {
                open_dataset(p, format="robomimic-hdf5").fingerprint,
                open_dataset(p, format="robomimic-hdf5", flip="rotate180").fingerprint,
                mapped.fingerprint,
            }
        )
        == 3
    )
    with pytest.raises(ValueError, match="flip='upside'"):
        open_dataset(p, format="robomimic-hdf5", flip="upside")
    with pytest.raises(DatasetFormatError, match="no obs key for camera 'top'"):
        open_dataset(p, format="robomimic-hdf5", cameras=["top"])


def test_robocasa_ep_meta_instruction(tmp_path):
    p = tmp_path / "robocasa.hdf5"
    with h5py.File(p, "w") as f:
        g = f.create_group("data/demo_0")
        g.attrs["ep_meta"] = json.dumps({"lang": "open the left drawer", "layout_id": 3})
        g.create_dataset("actions", data=np.zeros((2, 12), np.float32))
        g.create_dataset("obs/robot0_agentview_left_image", data=frames(2))
        g.create_dataset("obs/robot0_eye_in_hand_image", data=frames(2))
    r = open_dataset(p)
    assert r.instruction(0) == "open the left drawer"
    assert r.camera_keys == ("robot0_agentview_left", "robot0_eye_in_hand")


def test_pickle_reopens_handle(ours):
    path, eps = ours
    r = open_dataset(path)
    r.read_actions(0)  # opens the file handle
    r2 = pickle.loads(pickle.dumps(r))
    np.testing.assert_array_equal(r2.read_images(2, "corner", [1]), eps[2].images["corner"][[1]])
    r.close()


def test_fingerprint_changes_when_file_rewritten(ours):
    path, eps = ours
    before = open_dataset(path).fingerprint
    assert open_dataset(path).fingerprint == before
    write_robomimic_hdf5(path, eps[:2])
    assert open_dataset(path).fingerprint != before


def _demo_file(
    path, actions=(5, 3), image=(5, 4, 4, 3), image_dtype=np.uint8, num_samples=None, instruction="x"
):
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        if actions is not None:
            g.create_dataset("actions", data=np.zeros(actions, np.float32))
        g.create_dataset("obs/corner_image", data=np.zeros(image, image_dtype))
        if num_samples is not None:
            g.attrs["num_samples"] = num_samples
        if instruction is not None:
            g.attrs["instruction"] = instruction


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"actions": None}, r"data/demo_0/actions: missing dataset"),
        (
            {"image": (4, 4, 4, 3)},
            r"data/demo_0/obs/corner_image: expected \(5, h, w, 3\) uint8 frames, got \(4, 4, 4, 3\)",
        ),
        ({"image_dtype": np.float32}, r"data/demo_0/obs: no camera images found \(\(T, h, w, 3\) uint8\)"),
        ({"num_samples": 7}, r"attrs\['num_samples'\] = 7 but actions has 5 rows"),
        ({"instruction": None}, r"no language instruction .* pass instruction="),
    ],
)
def test_format_errors_name_file_key_expectation(tmp_path, kwargs, match):
    p = tmp_path / "bad.hdf5"
    _demo_file(p, **kwargs)
    with pytest.raises(DatasetFormatError, match=match) as err:
        open_dataset(p)
    assert str(p) in str(err.value)


def test_named_camera_with_wrong_dtype(tmp_path):
    p = tmp_path / "float_images.hdf5"
    _demo_file(p, image_dtype=np.float32)
    with pytest.raises(
        DatasetFormatError,
        match=r"obs/corner_image: expected \(5, h, w, 3\) uint8 frames, got \(5, 4, 4, 3\) float32",
    ):
        open_dataset(p, cameras=["corner"])


def test_missing_key_and_mismatched_dims_across_demos(tmp_path):
    p = tmp_path / "two.hdf5"
    with h5py.File(p, "w") as f:
        for n, (da, hw) in enumerate([(4, 4), (5, 4)]):
            g = f.create_group(f"data/demo_{n}")
            g.attrs["instruction"] = "x"
            g.create_dataset("actions", data=np.zeros((3, da), np.float32))
            g.create_dataset("obs/corner_image", data=np.zeros((3, hw, hw, 3), np.uint8))
    with pytest.raises(DatasetFormatError, match=r"demo_1/actions: action dim 5, expected 4"):
        open_dataset(p)
    with pytest.raises(DatasetFormatError, match=r"obs/proprio: missing state key"):
        open_dataset(p, state_keys=["proprio"], action_key="actions")
    with h5py.File(p, "w") as f:
        f.create_group("nodata")
    with pytest.raises(DatasetFormatError, match="missing group 'data'"):
        open_dataset(p)


def test_truncated_and_garbage_files(ours, tmp_path):
    path, _ = ours
    blob = path.read_bytes()
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DatasetFormatError, match=str(cut)):
        RobomimicHDF5Reader(cut).read_images(2, "gripperPOV")
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"definitely not hdf5" * 10)
    with pytest.raises(DatasetFormatError, match="not a readable HDF5 file"):
        open_dataset(junk)
    with pytest.raises(DatasetFormatError, match="without meta/info.json"):
        open_dataset(tmp_path)
    with pytest.raises(FileNotFoundError):
        open_dataset(tmp_path / "nope.hdf5")


def test_written_layout_is_what_robomimic_reads(ours):
    """robomimic's SequenceDataset (defaults: load_next_obs=True, dataset_keys actions/rewards/dones)."""
    path, eps = ours
    with h5py.File(path, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert set(env_args) >= {"env_name", "type", "env_kwargs"}
        assert env_args["env_kwargs"]["cameras"] == ["corner", "gripperPOV"]
        assert int(data.attrs["total"]) == sum(e.length for e in eps)
        assert sorted(data) == ["demo_0", "demo_1", "demo_2"]
        for i, ep in enumerate(eps):
            demo, T = data[f"demo_{i}"], ep.length
            assert set(demo) == {"actions", "obs", "next_obs", "rewards", "dones"}
            assert int(demo.attrs["num_samples"]) == T
            assert demo["actions"].shape == (T, 4)
            assert demo["rewards"].shape == (T,) and demo["rewards"].dtype == np.float32
            assert demo["dones"][:].tolist() == [0] * (T - 1) + [1]
            keys = {"corner_image", "gripperPOV_image", "robot0_proprio"}
            assert set(demo["obs"]) == set(demo["next_obs"]) == keys
            for key in keys:
                obs, nxt = demo["obs"][key][:], demo["next_obs"][key][:]
                assert nxt.shape == obs.shape and nxt.dtype == obs.dtype
                np.testing.assert_array_equal(nxt[:-1], obs[1:])  # next_obs[t] == obs[t + 1]
                np.testing.assert_array_equal(nxt[-1], obs[-1])  # no observation after the last action


def test_reader_ignores_next_obs(ours, tmp_path):
    path, eps = ours
    lean = tmp_path / "lean.hdf5"
    write_robomimic_hdf5(lean, eps, next_obs=False)
    with h5py.File(lean, "r") as f:
        assert "next_obs" not in f["data/demo_0"]
    assert lean.stat().st_size < 0.75 * path.stat().st_size
    # next_obs replaced by junk of another shape: nothing the reader returns changes, so it never reads it
    with h5py.File(path, "a") as f:
        del f["data/demo_1/next_obs/corner_image"]
        f["data/demo_1/next_obs/corner_image"] = np.zeros((2, 3), np.float64)
    full, small = open_dataset(path), open_dataset(lean)
    skip = ("path", "fingerprint")
    assert {k: v for k, v in full.describe().items() if k not in skip} == {
        k: v for k, v in small.describe().items() if k not in skip
    }
    for i, ep in enumerate(eps):
        np.testing.assert_array_equal(full.read_images(i, "corner"), ep.images["corner"])
        np.testing.assert_array_equal(full.read_state(i), small.read_state(i))
    assert open_dataset(path).fingerprint == full.fingerprint  # stable: caches keyed on it stay valid


def _import_robomimic_dataset(monkeypatch):
    """robomimic.utils.dataset, with robomimic's import-time extras stubbed (docs/facts.md section 8)."""
    import importlib.util
    import sys
    import types

    if importlib.util.find_spec("robomimic") is None:
        pytest.skip("robomimic is not installed")
    if importlib.util.find_spec("termcolor") is None:
        stub = types.ModuleType("termcolor")
        stub.colored = lambda text, *args, **kwargs: text
        monkeypatch.setitem(sys.modules, "termcolor", stub)
    for name in ("robomimic.algo", "robomimic.config"):  # they import torchvision, which fails here
        if name not in sys.modules:
            monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    try:
        import robomimic.utils.dataset as dataset
        import robomimic.utils.obs_utils as obs_utils
    except ImportError as err:
        pytest.skip(f"robomimic.utils.dataset does not import here: {err}")
    return dataset, obs_utils


@pytest.mark.slow
def test_robomimic_sequence_dataset_reads_our_file(ours, tmp_path, monkeypatch):
    rm_dataset, obs_utils = _import_robomimic_dataset(monkeypatch)
    path, eps = ours
    obs_utils.initialize_obs_modality_mapping_from_dict(
        {"rgb": ["corner_image", "gripperPOV_image"], "low_dim": ["robot0_proprio"]}
    )
    obs_keys = ("corner_image", "gripperPOV_image", "robot0_proprio")
    for cache in (None, "all"):
        ds = rm_dataset.SequenceDataset(
            str(path),
            obs_keys=obs_keys,
            dataset_keys=("actions", "rewards", "dones"),
            seq_length=3,
            hdf5_cache_mode=cache,
            hdf5_use_swmr=False,
        )
        assert len(ds) == sum(e.length for e in eps)
        item = ds[eps[0].length + 2]  # demo_1, t = 2
        np.testing.assert_array_equal(item["actions"], eps[1].actions[2:5])
        np.testing.assert_array_equal(item["obs"]["corner_image"], eps[1].images["corner"][2:5])
        np.testing.assert_array_equal(item["next_obs"]["robot0_proprio"], eps[1].state[3:6])
    lean = tmp_path / "lean.hdf5"
    write_robomimic_hdf5(lean, eps, next_obs=False)
    with pytest.raises(KeyError):  # h5py: no data/demo_0/next_obs
        rm_dataset.SequenceDataset(
            str(lean), obs_keys, ("actions",), hdf5_cache_mode="all", hdf5_use_swmr=False
        )
    ds = rm_dataset.SequenceDataset(
        str(lean), obs_keys, ("actions",), hdf5_cache_mode="all", hdf5_use_swmr=False, load_next_obs=False
    )
    assert "next_obs" not in ds[0]
