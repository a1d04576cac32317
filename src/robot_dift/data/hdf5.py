"""robomimic-layout HDF5 demonstrations: ours (`robot-dift demos`), LIBERO and RoboCasa.

Layout read here (robomimic convention; docs/facts.md section 4):

    data.attrs["env_args"]        JSON {"env_name", "type", "env_kwargs": {"cameras" | "camera_names", ...}}
    data.attrs["problem_info"]    JSON {"language_instruction": ...}              (LIBERO)
    data/demo_<i>.attrs           num_samples, instruction (ours), ep_meta JSON {"lang": ...} (RoboCasa)
    data/demo_<i>/actions         (T, Da) float
    data/demo_<i>/obs/<key>       (T, h, w, 3) uint8 images, (T, d) float low-dim observations
    data/demo_<i>/next_obs/<key>  the observation after each action (robomimic's own datasets and
                                  ours; LIBERO has none); not read here: readers only use obs/
    data/demo_<i>/rewards, dones  (T,) (robomimic's SequenceDataset reads them by default)
    mask/<filter>                 array of demo names (robomimic filter keys, e.g. "train", "valid")

Camera obs keys differ by source: ours `<camera>_image` (e.g. corner_image, gripperPOV_image),
LIBERO `agentview_rgb` / `eye_in_hand_rgb`, RoboCasa `robot0_agentview_left_image`,
`robot0_eye_in_hand_image`. Pass `cameras` to choose and name them; the default takes the
cameras listed in env_args, or else every (T, h, w, 3) uint8 obs key.

Image orientation: LIBERO's stored frames are upside down (the robosuite/OpenGL convention). A
LIBERO file is best opened with `robot_dift.data.libero` (what `open_dataset` picks for it), which
reverses the rows (`flip="vertical"`, `img[::-1]`): projecting the scene's geoms through the camera
model showed that to be the upright view, while the 180 degree rotation openpi applies
(`flip="rotate180"`, `img[::-1, ::-1]`) mirrors it left-right (docs/benchmarks.md). Ours and
RoboCasa need no flip ("none").

h5py is imported inside the functions that need it: `robot_dift.data` is imported by the policy
and the server, which never read a dataset, and h5py costs ~0.15 s to import.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from robot_dift.data.base import (
    FLIP_MODES,
    DatasetFormatError,
    Episode,
    EpisodeReader,
    FlipMode,
    apply_flip,
    as_frame_indices,
    file_fingerprint,
    hash_json,
)
from robot_dift.io_utils import atomic_file

_DEMO_RE = re.compile(r"^demo_(\d+)$")
_IMAGE_SUFFIXES = ("_image", "_rgb")
DEFAULT_STATE_KEY = "robot0_proprio"  # what our demo writer stores: (T, 4) hand xyz + gripper
HDF5_SUFFIXES = (".hdf5", ".h5", ".he5")


def is_hdf5_file(path: Path) -> bool:
    """True when `path` is an HDF5 file, by its signature (not its name): the registry's probe."""
    import h5py  # lazy: heavy dependency (h5py)

    return path.is_file() and h5py.is_hdf5(path)


def why_not_hdf5(path: Path) -> str | None:
    """Why a file named like HDF5 is not one (for open_dataset's error); None if not named so."""
    if path.is_file() and path.suffix.lower() in HDF5_SUFFIXES:
        return "not a readable HDF5 file (corrupt or truncated; no HDF5 signature)"
    return None


def _attr_str(value: object) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _attr_str(value.item())
    return str(value)


def _json_attr(attrs, name: str, where: str) -> dict | None:
    if name not in attrs:
        return None
    text = _attr_str(attrs[name])
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise DatasetFormatError(f"{where}.attrs[{name!r}] is not valid JSON ({err}): {text[:80]!r}") from err
    if not isinstance(value, dict):
        raise DatasetFormatError(f"{where}.attrs[{name!r}] must be a JSON object, got {type(value).__name__}")
    return value


class RobomimicHDF5Reader(EpisodeReader):
    """Episodes of a robomimic-layout HDF5 file.

    Args:
        path: the .hdf5 file.
        cameras: which obs keys are cameras. None: env_args' camera list (as `<camera>_image`)
            when every listed camera has such a key, else every (T, h, w, 3) uint8 obs key, named
            without its `_image` / `_rgb` suffix (LIBERO: "agentview", "eye_in_hand").
            A sequence: camera names or obs keys (`corner` finds obs/corner_image). A mapping:
            camera name -> obs key, e.g. {"agentview": "agentview_rgb", "wrist": "eye_in_hand_rgb"}.
        state_keys: low-dim obs keys concatenated (in order) into the state; None = no state;
            "auto" = `robot0_proprio` (ours) if the file has it, else no state.
        action_key: dataset under each demo holding the actions.
        filter_key: a robomimic filter (mask/<filter_key>) selecting demos, e.g. "train".
        instruction: override the language instruction of every episode (files without one).
        flip: "none", "vertical" or "rotate180" (LIBERO's stored frames need "vertical": rows reversed).

    Demos are ordered by their numeric index (demo_2 before demo_10); groups under data/ not
    named demo_<int> are not episodes and are ignored.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        cameras: Sequence[str] | Mapping[str, str] | None = None,
        state_keys: Sequence[str] | Literal["auto"] | None = "auto",
        action_key: str = "actions",
        filter_key: str | None = None,
        instruction: str | None = None,
        flip: FlipMode = "none",
    ) -> None:
        import h5py  # lazy: heavy dependency (h5py)

        self._path = Path(path)
        if flip not in FLIP_MODES:
            raise ValueError(f"flip={flip!r}; expected one of {FLIP_MODES}")
        if instruction is not None and not isinstance(instruction, str):
            raise ValueError(f"instruction must be a str or None, got {type(instruction).__name__}")
        self._flip = flip
        self._action_key = action_key
        self._filter_key = filter_key
        self._instruction_override = instruction
        self._file = None
        self._pid = None
        if not self._path.is_file():
            raise FileNotFoundError(f"HDF5 dataset not found: {self._path}")
        try:
            f = h5py.File(self._path, "r")
        except OSError as err:
            raise DatasetFormatError(
                f"{self._path}: cannot open as HDF5 (corrupt or truncated file): {err}"
            ) from err
        try:
            self._scan(f, cameras, state_keys)
        finally:
            f.close()

    # -- opening and validation -------------------------------------------------------------

    def _where(self, key: str) -> str:
        return f"{self._path}:{key}"

    def _scan(self, f, cameras, state_keys) -> None:
        import h5py  # lazy: heavy dependency (h5py)

        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise DatasetFormatError(
                f"{self._where('data')}: missing group 'data' (expected the robomimic layout)"
            )
        data = f["data"]
        self._env_args = _json_attr(data.attrs, "env_args", self._where("data"))
        self._problem_info = _json_attr(data.attrs, "problem_info", self._where("data"))

        names = self._select_demos(f, data)
        self._demos = names
        first_obs = self._group(data, f"{names[0]}/obs")

        self._camera_obs = self._resolve_cameras(first_obs, cameras)
        if state_keys == "auto":
            state_keys = (DEFAULT_STATE_KEY,) if DEFAULT_STATE_KEY in first_obs else None
        elif isinstance(state_keys, str):
            raise ValueError(f"state_keys must be a sequence of obs keys, 'auto' or None, got {state_keys!r}")
        self._state_keys = tuple(state_keys) if state_keys is not None else None
        if self._state_keys is not None and not self._state_keys:
            raise ValueError("state_keys is empty; pass None for no state")

        lengths, action_dim, state_dims, image_shapes = [], None, None, {}
        for name in names:
            demo = self._group(data, name)
            T, da = self._check_2d(demo, self._action_key, f"data/{name}")
            if action_dim is None:
                action_dim = da
            elif da != action_dim:
                raise DatasetFormatError(
                    f"{self._where(f'data/{name}/{self._action_key}')}: action dim {da}, expected {action_dim} "
                    "(as in the first demo)"
                )
            if "num_samples" in demo.attrs and int(demo.attrs["num_samples"]) != T:
                raise DatasetFormatError(
                    f"{self._where(f'data/{name}')}.attrs['num_samples'] = {int(demo.attrs['num_samples'])} "
                    f"but {self._action_key} has {T} rows"
                )
            obs = self._group(data, f"{name}/obs")
            self._check_cameras(name, obs, T, image_shapes)
            if self._state_keys is not None:
                dims = self._state_key_dims(name, obs, T)
                if state_dims is None:
                    state_dims = dims
                elif dims != state_dims:
                    raise DatasetFormatError(
                        f"{self._where(f'data/{name}/obs')}: state dims {dims} for {list(self._state_keys)}, "
                        f"expected {state_dims}"
                    )
            lengths.append(T)
        self._lengths = lengths
        self._action_dim = int(action_dim)
        self._state_dim = int(sum(state_dims)) if state_dims is not None else None
        self._image_shapes = image_shapes
        self._instructions = [self._find_instruction(self._group(data, n), n) for n in names]
        self._fingerprint = (
            file_fingerprint(self._path)
            + ":"
            + hash_json(
                {
                    "demos": names,
                    "lengths": lengths,
                    "cameras": self._camera_obs,
                    "state_keys": self._state_keys,
                    "action_key": self._action_key,
                    "filter_key": self._filter_key,
                    "instruction": self._instruction_override,
                    "flip": self._flip,
                }
            )
        )

    def _select_demos(self, f, data) -> list[str]:
        """The demo_<i> groups in numeric order, narrowed by the filter key if one is given."""
        numbered = []
        for name in data.keys():
            m = _DEMO_RE.match(name)
            if m:
                numbered.append((int(m.group(1)), name))
        numbered.sort()
        names = [name for _, name in numbered]
        if self._filter_key is not None:
            if "mask" not in f or self._filter_key not in f["mask"]:
                available = sorted(f["mask"].keys()) if "mask" in f else []
                raise DatasetFormatError(
                    f"{self._where('mask/' + self._filter_key)}: filter key {self._filter_key!r} not found; "
                    f"available filter keys: {available}"
                )
            selected = {_attr_str(v) for v in f["mask"][self._filter_key][()]}
            unknown = sorted(selected - set(names))
            if unknown:
                raise DatasetFormatError(
                    f"{self._where('mask/' + self._filter_key)}: lists demos not under data/: {unknown[:5]}"
                )
            names = [n for n in names if n in selected]
        if not names:
            raise DatasetFormatError(
                f"{self._where('data')}: no demo_<i> groups"
                + (f" selected by filter key {self._filter_key!r}" if self._filter_key else "")
            )
        return names

    def _check_cameras(self, name: str, obs, T: int, image_shapes: dict) -> None:
        """Each camera's frames in demo `name`: (T, h, w, 3) uint8, one size across demos."""
        for cam, key in self._camera_obs.items():
            where = f"data/{name}/obs/{key}"
            if key not in obs:
                raise DatasetFormatError(
                    f"{self._where(where)}: missing camera {cam!r}; obs keys are {sorted(obs.keys())}"
                )
            ds = obs[key]
            if ds.ndim != 4 or ds.shape[0] != T or ds.shape[3] != 3 or ds.dtype != np.uint8:
                raise DatasetFormatError(
                    f"{self._where(where)}: expected ({T}, h, w, 3) uint8 frames, got {ds.shape} {ds.dtype}"
                )
            hw = (int(ds.shape[1]), int(ds.shape[2]))
            if image_shapes.setdefault(cam, hw) != hw:
                raise DatasetFormatError(
                    f"{self._where(where)}: frames are {hw}, expected {image_shapes[cam]} (as in the first demo)"
                )

    def _state_key_dims(self, name: str, obs, T: int) -> list[int]:
        """The width of each state key in demo `name` ((T,) or (T, d) arrays)."""
        dims = []
        for key in self._state_keys:
            where = f"data/{name}/obs/{key}"
            if key not in obs:
                raise DatasetFormatError(
                    f"{self._where(where)}: missing state key; obs keys are {sorted(obs.keys())}"
                )
            ds = obs[key]
            if ds.ndim not in (1, 2) or ds.shape[0] != T:
                raise DatasetFormatError(f"{self._where(where)}: expected ({T}, d) state, got {ds.shape}")
            dims.append(1 if ds.ndim == 1 else int(ds.shape[1]))
        return dims

    def _group(self, parent, key: str):
        import h5py  # lazy: heavy dependency (h5py)

        if key not in parent or not isinstance(parent[key], h5py.Group):
            raise DatasetFormatError(f"{self._where(parent.name.lstrip('/') + '/' + key)}: missing group")
        return parent[key]

    def _check_2d(self, group, key: str, where: str) -> tuple[int, int]:
        import h5py  # lazy: heavy dependency (h5py)

        full = f"{where}/{key}"
        if key not in group or not isinstance(group[key], h5py.Dataset):
            raise DatasetFormatError(f"{self._where(full)}: missing dataset; keys are {sorted(group.keys())}")
        ds = group[key]
        if ds.ndim != 2 or ds.shape[0] < 1 or not np.issubdtype(ds.dtype, np.number):
            raise DatasetFormatError(
                f"{self._where(full)}: expected (T, Da) numbers with T >= 1, got {ds.shape} {ds.dtype}"
            )
        return int(ds.shape[0]), int(ds.shape[1])

    def _resolve_cameras(self, first_obs, cameras) -> dict[str, str]:
        where = self._where(f"data/{self._demos[0]}/obs")
        keys = sorted(first_obs.keys())
        if isinstance(cameras, str):
            raise ValueError(f"cameras must be a sequence or mapping of names, got the string {cameras!r}")
        if isinstance(cameras, Mapping):
            mapping = {str(k): str(v) for k, v in cameras.items()}
        elif cameras is not None:
            mapping = {}
            for cam in cameras:
                for key in (cam, *(cam + s for s in _IMAGE_SUFFIXES)):
                    if key in first_obs:
                        mapping[cam] = key
                        break
                else:
                    raise DatasetFormatError(f"{where}: no obs key for camera {cam!r}; obs keys are {keys}")
        else:
            env_kwargs = (self._env_args or {}).get("env_kwargs", {})
            listed = [str(c) for c in env_kwargs.get("cameras") or env_kwargs.get("camera_names") or []]
            # env_args' camera list when each has an obs key (ours, RoboCasa); otherwise (LIBERO
            # lists "robot0_eye_in_hand" but stores "eye_in_hand_rgb") every image obs key.
            resolved = {c: next((c + s for s in _IMAGE_SUFFIXES if c + s in first_obs), None) for c in listed}
            if listed and all(resolved.values()):
                mapping = resolved
            else:
                mapping = {}
                for key in keys:
                    ds = first_obs[key]
                    if getattr(ds, "ndim", 0) == 4 and ds.shape[3] == 3 and ds.dtype == np.uint8:
                        name = key
                        for s in _IMAGE_SUFFIXES:
                            if key.endswith(s):
                                name = key[: -len(s)]
                        mapping[name] = key
        if not mapping:
            raise DatasetFormatError(
                f"{where}: no camera images found ((T, h, w, 3) uint8); obs keys are {keys}"
            )
        return mapping

    def _find_instruction(self, demo, name: str) -> str:
        if self._instruction_override is not None:
            return self._instruction_override
        if "instruction" in demo.attrs:
            return _attr_str(demo.attrs["instruction"])
        ep_meta = _json_attr(demo.attrs, "ep_meta", self._where(f"data/{name}"))
        if ep_meta and "lang" in ep_meta:
            return str(ep_meta["lang"])
        if self._problem_info and "language_instruction" in self._problem_info:
            lang = self._problem_info["language_instruction"]
            return " ".join(lang) if isinstance(lang, list) else str(lang)
        raise DatasetFormatError(
            f"{self._where(f'data/{name}')}: no language instruction (looked for attrs['instruction'], "
            "attrs['ep_meta'] 'lang', data.attrs['problem_info'] 'language_instruction'); "
            "pass instruction='...' to set one"
        )

    # -- file handle (one per process) -------------------------------------------------------

    def _h5(self):
        import h5py  # lazy: heavy dependency (h5py)

        if self._file is None or self._pid != os.getpid():
            try:
                self._file = h5py.File(self._path, "r")
            except OSError as err:
                raise DatasetFormatError(f"{self._path}: cannot open as HDF5: {err}") from err
            self._pid = os.getpid()
        return self._file

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __enter__(self) -> RobomimicHDF5Reader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"] = None
        state["_pid"] = None
        return state

    def _read(self, key: str, rows: np.ndarray | None = None) -> np.ndarray:
        """Rows of data/<key> (all when None); `rows` sorted unique."""
        try:
            ds = self._h5()["data"][key]
            if rows is None:
                return ds[()]
            if len(rows) and rows[-1] - rows[0] + 1 == len(rows):
                return ds[int(rows[0]) : int(rows[-1]) + 1]
            return ds[rows]
        except (OSError, KeyError) as err:
            raise DatasetFormatError(
                f"{self._where('data/' + key)}: read failed (truncated or corrupt file?): {err}"
            ) from err

    # -- EpisodeReader -----------------------------------------------------------------------

    @property
    def path(self) -> Path:
        return self._path

    @property
    def num_episodes(self) -> int:
        return len(self._demos)

    def episode_length(self, i: int) -> int:
        return self._lengths[self.check_episode(i)]

    @property
    def camera_keys(self) -> tuple[str, ...]:
        return tuple(self._camera_obs)

    @property
    def camera_obs_keys(self) -> dict[str, str]:
        """camera name -> obs key in the file."""
        return dict(self._camera_obs)

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def state_dim(self) -> int | None:
        return self._state_dim

    @property
    def state_keys(self) -> tuple[str, ...] | None:
        """The obs keys concatenated (in order) into each step's state (None: opened without state)."""
        return self._state_keys

    @property
    def demo_names(self) -> tuple[str, ...]:
        return tuple(self._demos)

    @property
    def env_args(self) -> dict | None:
        return self._env_args

    def demo_attrs(self, i: int) -> dict:
        attrs = self._h5()["data"][self._demos[self.check_episode(i)]].attrs
        return {
            k: (_attr_str(v) if isinstance(v, bytes | str) else np.asarray(v).tolist())
            for k, v in attrs.items()
        }

    def instruction(self, i: int) -> str:
        return self._instructions[self.check_episode(i)]

    def image_shape(self, camera: str) -> tuple[int, int]:
        return self._image_shapes[self.check_camera(camera)]

    @property
    def fingerprint(self) -> str:
        return self._fingerprint

    def read_actions(self, i: int) -> np.ndarray:
        name = self._demos[self.check_episode(i)]
        return np.asarray(self._read(f"{name}/{self._action_key}"), dtype=np.float32)  # (T, Da)

    def read_state(self, i: int) -> np.ndarray:
        if self._state_keys is None:
            raise ValueError(f"{self._path} was opened without state (state_keys=None)")
        name = self._demos[self.check_episode(i)]
        parts = []
        for key in self._state_keys:
            x = np.asarray(self._read(f"{name}/obs/{key}"), dtype=np.float32)
            parts.append(x[:, None] if x.ndim == 1 else x)
        return np.concatenate(parts, axis=1)  # (T, Ds)

    def read_images(
        self, i: int, camera: str, frame_indices: Sequence[int] | np.ndarray | None = None
    ) -> np.ndarray:
        i = self.check_episode(i)
        key = f"{self._demos[i]}/obs/{self._camera_obs[self.check_camera(camera)]}"
        if frame_indices is None:
            frames = self._read(key)  # (T, h, w, 3)
        else:
            idx = as_frame_indices(frame_indices, self._lengths[i], self._where("data/" + key))
            rows, inverse = np.unique(idx, return_inverse=True)
            frames = self._read(key, rows)[inverse]  # (n, h, w, 3)
        return apply_flip(frames, self._flip)


def next_observations(x: np.ndarray) -> np.ndarray:
    """(T, ...) observations -> (T, ...) next observations: out[t] = x[t + 1], out[T - 1] = x[T - 1].

    robomimic's dataset_states_to_obs.py gets the last next observation by playing the final
    action in the simulator; a stored episode has no observation after its last action, so the
    final one is repeated.
    """
    return np.concatenate([x[1:], x[-1:]], axis=0)


def write_robomimic_hdf5(
    path: str | os.PathLike,
    episodes: Iterable[Episode],
    env_args: dict | None = None,
    filter_keys: Mapping[str, Sequence[int]] | None = None,
    state_key: str = DEFAULT_STATE_KEY,
    next_obs: bool = True,
) -> int:
    """Write episodes in our robomimic layout, atomically (temp file, then rename). Returns the count.

    Images go to obs/<camera>_image, state (when present) to obs/<state_key>, the instruction to
    the demo's attrs. `filter_keys` maps a filter name to episode indices (mask/<name>). Used to
    convert other datasets (e.g. LeRobot) into the layout `RobomimicHDF5Reader` and LIBERO-style
    tooling read; `robot-dift demos` has its own resumable writer with the same layout.

    For robomimic's `SequenceDataset` with its defaults, each demo also gets
    next_obs/<key> (`next_observations`: the final observation repeated at the last step; pass
    next_obs=False to halve the file when only our readers use it, then robomimic needs
    `load_next_obs=False`), dones (T,) uint8, 1 at the last step (robomimic's done_mode 1), and
    rewards (T,) float32 zeros: episodes carry no reward, and zeros are what SequenceDataset
    itself substitutes for a missing rewards key when it caches the file.
    """
    import h5py  # lazy: heavy dependency (h5py)

    count, cameras, total = 0, None, 0
    with atomic_file(path, fsync=False) as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            for ep in episodes:
                if cameras is None:
                    cameras = list(ep.images)
                elif list(ep.images) != cameras:
                    raise ValueError(f"episode {count} has cameras {list(ep.images)}, expected {cameras}")
                demo = data.create_group(f"demo_{count}")
                demo.create_dataset("actions", data=ep.actions)
                groups = [(demo.create_group("obs"), lambda x: x)]
                if next_obs:
                    groups.append((demo.create_group("next_obs"), next_observations))
                for group, shift in groups:
                    for cam, frames in ep.images.items():
                        group.create_dataset(
                            f"{cam}_image", data=shift(frames), chunks=(1, *frames.shape[1:])
                        )
                    if ep.state is not None:
                        group.create_dataset(state_key, data=shift(ep.state))
                dones = np.zeros(ep.length, np.uint8)
                dones[-1] = 1
                demo.create_dataset("rewards", data=np.zeros(ep.length, np.float32))
                demo.create_dataset("dones", data=dones)
                demo.attrs["num_samples"] = ep.length
                demo.attrs["instruction"] = ep.instruction
                for k, v in ep.metadata.items():
                    demo.attrs[k] = v if isinstance(v, int | float | str | bool) else json.dumps(v)
                total += ep.length
                count += 1
            if count == 0:
                raise ValueError("write_robomimic_hdf5: no episodes given")
            args = dict(env_args or {"env_name": "unknown", "type": "unknown", "env_kwargs": {}})
            args.setdefault("env_kwargs", {})
            args["env_kwargs"] = {**args["env_kwargs"], "cameras": cameras}
            data.attrs["env_args"] = json.dumps(args)
            data.attrs["total"] = total
            for name, indices in (filter_keys or {}).items():
                bad = [j for j in indices if not 0 <= j < count]
                if bad:
                    raise ValueError(
                        f"filter key {name!r}: episode indices {bad} out of range 0..{count - 1}"
                    )
                f.create_dataset(f"mask/{name}", data=np.array([f"demo_{j}".encode() for j in indices]))
    return count
