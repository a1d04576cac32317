"""LeRobot v3.0: write real parquet + MP4 files, read them back, and reject broken ones clearly."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from robot_dift.data import (
    DatasetFormatError,
    Episode,
    LeRobotV3Reader,
    compute_stats,
    episodes_from_reader,
    open_dataset,
    write_lerobot_v3,
    write_robomimic_hdf5,
)

H, W = 24, 32
CODEC_MEAN_TOL = 4.0  # mean |error| in uint8 levels for smooth frames at crf 18


def smooth_frames(T, seed):
    """Smooth gradients whose brightness steps by 12 per frame, so each frame is identifiable."""
    y, x = np.mgrid[0:H, 0:W]
    base = 2 * x + 2 * y + 10 * seed  # (H, W)
    out = np.empty((T, H, W, 3), np.uint8)
    for t in range(T):
        out[t, ..., 0] = np.clip(base + 12 * t, 0, 255)
        out[t, ..., 1] = np.clip(160 - base // 2 + 5 * t, 0, 255)
        out[t, ..., 2] = 90 + 3 * seed
    return out


def make_episodes(lengths=(6, 11, 4, 9, 7)):
    rng = np.random.default_rng(0)
    return [
        Episode(
            actions=rng.normal(size=(T, 7)).astype(np.float32),
            images={"front": smooth_frames(T, i), "wrist": smooth_frames(T, i + 7)},
            instruction=["pick the cube", "open the drawer"][i % 2],
            state=rng.normal(size=(T, 3)).astype(np.float32),
        )
        for i, T in enumerate(lengths)
    ]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    eps = make_episodes()
    root = tmp_path_factory.mktemp("lerobot") / "ds"
    # 2 episodes per file and 2 files per chunk -> files in chunk-000 and chunk-001
    info = write_lerobot_v3(root, eps, fps=10, episodes_per_file=2, chunks_size=2)
    return root, eps, info


def test_layout_on_disk(dataset):
    root, eps, info = dataset
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 5 and info["total_tasks"] == 2
    assert info["total_frames"] == sum(e.length for e in eps)
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    assert (root / "data/chunk-001/file-000.parquet").is_file()  # the 5th episode: file 2 -> chunk 1
    assert (root / "videos/observation.images.wrist/chunk-001/file-000.mp4").is_file()
    data = pq.read_table(root / "data/chunk-000/file-001.parquet")
    assert set(data.column_names) >= {
        "index",
        "episode_index",
        "frame_index",
        "timestamp",
        "task_index",
        "action",
    }
    assert data["episode_index"].to_pylist()[0] == 2 and data["index"].to_pylist()[0] == 6 + 11
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    ep3 = episodes[3]
    assert ep3["videos/observation.images.front/from_timestamp"] == pytest.approx(
        4 / 10
    )  # after episode 2 (4 frames)
    assert ep3["dataset_from_index"] == 6 + 11 + 4 and ep3["tasks"] == ["open the drawer"]
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == [
        "task"
    ]  # LeRobot reads it with pandas


def test_roundtrip_actions_exact_images_within_codec_tolerance(dataset):
    root, eps, _ = dataset
    r = open_dataset(root)
    assert isinstance(r, LeRobotV3Reader)
    assert r.camera_keys == ("front", "wrist") and r.action_dim == 7 and r.state_dim == 3
    assert r.image_shape("front") == (H, W) and r.num_episodes == 5
    for i, ep in enumerate(eps):
        assert r.episode_length(i) == ep.length and r.instruction(i) == ep.instruction
        np.testing.assert_array_equal(r.read_actions(i), ep.actions)
        np.testing.assert_array_equal(r.read_state(i), ep.state)
        for cam in ("front", "wrist"):
            got = r.read_images(i, cam)  # (T, H, W, 3) decoded
            assert got.shape == ep.images[cam].shape and got.dtype == np.uint8
            err = np.abs(got.astype(int) - ep.images[cam].astype(int)).mean(axis=(1, 2, 3))  # (T,)
            assert err.max() < CODEC_MEAN_TOL, err
    # random access: each requested frame is its own source frame, not a neighbour
    ref = eps[3].images["wrist"]
    got = r.read_images(3, "wrist", [8, 0, 5, 5])
    for g, f in zip(got, [8, 0, 5, 5], strict=True):
        errs = np.abs(ref.astype(int) - g.astype(int)).mean(axis=(1, 2, 3))  # (T,)
        assert int(np.argmin(errs)) == f


def test_reader_pickles_for_dataloader_workers(dataset):
    import pickle

    root, eps, _ = dataset
    r = open_dataset(root)
    r.read_actions(0)  # fills the parquet table cache
    r2 = pickle.loads(pickle.dumps(r))
    np.testing.assert_array_equal(r2.read_actions(3), eps[3].actions)
    assert r2.fingerprint == r.fingerprint


def test_precomputed_stats_and_subset(dataset):
    root, eps, _ = dataset
    r = open_dataset(root)
    pre = r.precomputed_stats()
    computed = compute_stats(r)
    for key in ("action", "state"):
        np.testing.assert_allclose(pre[key]["mean"], computed[key].mean, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(pre[key]["max"], computed[key].max, rtol=1e-6)
    sub = LeRobotV3Reader(root, episodes=[4, 1], cameras=["wrist"], state_key=None)
    assert sub.num_episodes == 2 and sub.episode_index(0) == 4 and sub.camera_keys == ("wrist",)
    assert sub.precomputed_stats() is None  # stats.json covers all episodes, not this subset
    np.testing.assert_array_equal(sub.read_actions(1), eps[1].actions)
    assert sub.fingerprint != r.fingerprint
    flipped = LeRobotV3Reader(root, flip="rotate180")
    np.testing.assert_array_equal(
        flipped.read_images(2, "front", [1]), r.read_images(2, "front", [1])[:, ::-1, ::-1]
    )
    assert flipped.fingerprint != r.fingerprint
    with pytest.raises(ValueError, match=r"episodes \[9\] not in"):
        LeRobotV3Reader(root, episodes=[9])


def test_convert_hdf5_to_lerobot_with_mpeg4(tmp_path):
    eps = make_episodes((5, 3))
    write_robomimic_hdf5(tmp_path / "demos.hdf5", eps)
    src = open_dataset(tmp_path / "demos.hdf5")
    write_lerobot_v3(tmp_path / "conv", episodes_from_reader(src), fps=20, codec="mpeg4")
    dst = open_dataset(tmp_path / "conv")
    assert dst.info["features"]["observation.images.front"]["info"]["video.codec"] == "mpeg4"
    np.testing.assert_array_equal(dst.read_actions(0), src.read_actions(0))
    err = np.abs(dst.read_images(1, "front").astype(int) - src.read_images(1, "front").astype(int)).mean()
    assert err < CODEC_MEAN_TOL
    with pytest.raises(FileExistsError):
        write_lerobot_v3(tmp_path / "conv", eps, fps=20)


def test_av1_like_lerobot_default(tmp_path):
    eps = make_episodes((5,))
    write_lerobot_v3(tmp_path / "av1", eps, fps=10, codec="libsvtav1", crf=30)
    r = open_dataset(tmp_path / "av1")
    assert r.info["features"]["observation.images.wrist"]["info"]["video.codec"] == "av1"
    err = np.abs(r.read_images(0, "wrist").astype(int) - eps[0].images["wrist"].astype(int)).mean()
    assert err < 2 * CODEC_MEAN_TOL


def test_instruction_from_tasks_parquet_without_tasks_column(dataset, tmp_path):
    import shutil

    root, eps, _ = dataset
    copy = tmp_path / "notasks"
    shutil.copytree(root, copy)
    ep_file = copy / "meta/episodes/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(ep_file).drop_columns(["tasks"]), ep_file)
    r = open_dataset(copy)
    assert [r.instruction(i) for i in range(5)] == [e.instruction for e in eps]


def _copy(root, tmp_path, name):
    import shutil

    dst = tmp_path / name
    shutil.copytree(root, dst)
    return dst


def test_format_errors(dataset, tmp_path):
    root, _, _ = dataset
    old = _copy(root, tmp_path, "v21")
    info = json.loads((old / "meta/info.json").read_text())
    (old / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(
        DatasetFormatError, match=r"info.json: codebase_version 'v2.1'; this reader supports LeRobot v3"
    ):
        open_dataset(old)

    broken = _copy(root, tmp_path, "badjson")
    (broken / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetFormatError, match="info.json: not valid JSON"):
        open_dataset(broken)

    nocol = _copy(root, tmp_path, "nocol")
    ep_file = nocol / "meta/episodes/chunk-000/file-000.parquet"
    pq.write_table(
        pq.read_table(ep_file).drop_columns(["videos/observation.images.wrist/from_timestamp"]), ep_file
    )
    with pytest.raises(
        DatasetFormatError,
        match=r"file-000.parquet: missing episode columns \['videos/observation.images.wrist/from_timestamp'\]",
    ):
        open_dataset(nocol)
    assert open_dataset(nocol, cameras=["front"]).camera_keys == ("front",)  # other camera still readable

    with pytest.raises(
        DatasetFormatError,
        match=r"camera 'top' -> feature 'observation.images.top' is not a video/image feature",
    ):
        open_dataset(root, cameras=["top"])
    with pytest.raises(DatasetFormatError, match=r"features has no 'actions'"):
        open_dataset(root, action_key="actions")


def test_shapes_disagreeing_with_info_json(dataset, tmp_path):
    root, _, _ = dataset
    bad = _copy(root, tmp_path, "shapes")
    info = json.loads((bad / "meta/info.json").read_text())
    info["features"]["observation.images.front"]["shape"] = [32, 32, 3]
    (bad / "meta/info.json").write_text(json.dumps(info))
    r = open_dataset(bad)  # an image shape is only known once a frame is decoded
    with pytest.raises(
        DatasetFormatError, match=r"file-000.mp4: frames are \(24, 32, 3\), info.json says \(32, 32, 3\)"
    ):
        r.read_images(0, "front", [0])


def test_variable_length_action_lists_are_checked_when_read(dataset, tmp_path):
    import pyarrow as pa

    root, eps, _ = dataset
    var = _copy(root, tmp_path, "varlist")
    for data in sorted(var.glob("data/chunk-*/file-*.parquet")):
        table = pq.read_table(data)
        i = table.column_names.index("action")
        table = table.set_column(i, "action", table["action"].cast(pa.list_(pa.float32())))
        pq.write_table(table, data)
    np.testing.assert_array_equal(open_dataset(var).read_actions(1), eps[1].actions)
    info = json.loads((var / "meta/info.json").read_text())
    info["features"]["action"]["shape"] = [6]
    (var / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        DatasetFormatError,
        match=r"file-000.parquet:action: expected 6 rows of 6 values \(the feature's shape in meta/info.json\)",
    ):
        open_dataset(var).read_actions(0)


def _set(path, value):
    """info.json mutation: set the (nested) key `path` to `value`."""

    def mutate(info):
        *parents, last = path
        d = info
        for k in parents:
            d = d[k]
        d[last] = value
        return info

    return mutate


def _drop(path):
    def mutate(info):
        *parents, last = path
        d = info
        for k in parents:
            d = d[k]
        del d[last]
        return info

    return mutate


ACTION = ("features", "action")
FRONT = ("features", "observation.images.front")

# (case id, mutation of info.json, text the message must hold besides the file name)
BAD_INFO = [
    ("file-is-array", lambda info: [info], "the top level must be a JSON object"),
    ("file-is-string", lambda info: "v3.0", "the top level must be a JSON object"),
    ("features-list", lambda info: {**info, "features": list(info["features"].values())}, "features must be"),
    ("features-empty", _set(("features",), {}), "features is empty"),
    ("no-features", _drop(("features",)), "missing field 'features'"),
    ("no-fps", _drop(("fps",)), "missing field 'fps'"),
    ("no-version", _drop(("codebase_version",)), "missing field 'codebase_version'"),
    ("version-int", _set(("codebase_version",), 3), "codebase_version 3"),
    (
        "fps-word",
        _set(("fps",), "twenty"),
        "fps must be a positive number (frames per second, e.g. 20), got 'twenty'",
    ),
    ("fps-zero", _set(("fps",), 0), "fps must be a positive number"),
    ("fps-negative", _set(("fps",), -10), "got -10"),
    ("fps-bool", _set(("fps",), True), "fps must be a positive number"),
    ("fps-null", _set(("fps",), None), "fps must be a positive number"),
    ("fps-nan", _set(("fps",), float("nan")), "got nan"),
    ("feature-string", _set(ACTION, "float32"), "features['action'] must be a JSON object"),
    ("feature-no-dtype", _drop((*ACTION, "dtype")), "features['action']: missing field 'dtype'"),
    ("feature-no-shape", _drop((*ACTION, "shape")), "features['action']: missing field 'shape'"),
    ("dtype-int", _set((*ACTION, "dtype"), 7), "features['action'].dtype must be a string"),
    ("shape-int", _set((*ACTION, "shape"), 7), "features['action'].shape must be a non-empty list"),
    ("shape-empty", _set((*ACTION, "shape"), []), "features['action'].shape must be a non-empty list"),
    ("shape-zero", _set((*ACTION, "shape"), [0]), "got [0]"),
    ("shape-string", _set((*ACTION, "shape"), ["7"]), "got ['7']"),
    ("shape-float", _set((*ACTION, "shape"), [7.0]), "features['action'].shape"),
    ("shape-2d-action", _set((*ACTION, "shape"), [7, 1]), "features['action'] must be a 1-D numeric vector"),
    ("action-not-numeric", _set((*ACTION, "dtype"), "string"), "features['action'] must be a 1-D numeric"),
    (
        "action-wrong-width",
        _set((*ACTION, "shape"), [6]),
        "features['action'].shape is [6], but the 'action'",
    ),
    (
        "state-wrong-width",
        _set(("features", "observation.state", "shape"), [4]),
        "features['observation.state']",
    ),
    (
        "video-shape-2d",
        _set((*FRONT, "shape"), [24, 32]),
        "features['observation.images.front'].shape must be",
    ),
    ("names-number", _set((*ACTION, "names"), 5), "features['action'].names must be null"),
    ("data-path-int", _set(("data_path",), 42), "data_path must be a path template string"),
    ("data-path-field", _set(("data_path",), "data/{chunk}/x.parquet"), "data_path 'data/{chunk}/x.parquet'"),
    ("data-path-absolute", _set(("data_path",), "/d/{chunk_index}-{file_index}.parquet"), "must be relative"),
    ("video-path-missing", _drop(("video_path",)), "missing field 'video_path'"),
    ("video-path-spec", _set(("video_path",), "{video_key:d}/{chunk_index}/{file_index}"), "video_path"),
    ("total-episodes-str", _set(("total_episodes",), "5"), "total_episodes must be an integer >= 0, got '5'"),
    ("total-episodes-off", _set(("total_episodes",), 4), "lists 5 episodes"),
    ("total-frames-off", _set(("total_frames",), 1), "total_frames is 1, but"),
    ("total-frames-negative", _set(("total_frames",), -1), "total_frames must be an integer >= 0"),
    ("chunks-size-zero", _set(("chunks_size",), 0), "chunks_size must be an integer >= 1"),
]


@pytest.mark.parametrize("mutate, expected", [c[1:] for c in BAD_INFO], ids=[c[0] for c in BAD_INFO])
def test_malformed_info_json_names_file_key_and_value(dataset, tmp_path, mutate, expected):
    root, _, _ = dataset
    bad = _copy(root, tmp_path, "bad")
    info_path = bad / "meta/info.json"
    info_path.write_text(json.dumps(mutate(json.loads(info_path.read_text()))))
    with pytest.raises(DatasetFormatError) as err:
        open_dataset(bad)
    msg = str(err.value)
    assert msg.startswith(f"{info_path}: "), msg
    assert expected in msg, msg
    assert "stats.json" not in msg
    assert len(msg) < 400, msg  # bad values are shown cut short


def test_truncated_video_and_parquet(dataset, tmp_path):
    root, _, _ = dataset
    cut = _copy(root, tmp_path, "cut")
    video = cut / "videos/observation.images.front/chunk-000/file-000.mp4"
    blob = video.read_bytes()
    video.write_bytes(blob[: len(blob) // 3])
    r = open_dataset(cut)
    with pytest.raises(DatasetFormatError, match=str(video)):
        r.read_images(1, "front")
    data = cut / "data/chunk-000/file-001.parquet"
    data.write_bytes(data.read_bytes()[:100])
    with pytest.raises(DatasetFormatError, match=rf"{data}: cannot read data parquet"):
        r.read_actions(2)
    np.testing.assert_array_equal(r.read_actions(0), open_dataset(root).read_actions(0))  # other files fine


def test_rows_missing_from_data_file(dataset, tmp_path):
    root, _, _ = dataset
    short = _copy(root, tmp_path, "short")
    data = short / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    pq.write_table(table.slice(0, table.num_rows - 2), data)
    with pytest.raises(
        DatasetFormatError, match=r"file-000.parquet: 9 rows for episode 1, expected its length 11"
    ):
        open_dataset(short).read_actions(1)
