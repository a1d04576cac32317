"""LIBERO's own demonstration files, read for Stage II exactly as the LIBERO adapter shows the scene.

LIBERO publishes its datasets (e.g. `libero_10/<task>_demo.hdf5`, 50 demos per task) in the
robomimic layout, written by LIBERO's `create_dataset.py` from the env's raw observations:

    data.attrs["problem_info"]     JSON {"problem_name", "domain_name", "language_instruction"}
    data.attrs["env_args"]         JSON {"env_name", "env_kwargs": {"bddl_file_name", "camera_names", ...}}
    data.attrs["bddl_file_name"]   the task's BDDL file (and "bddl_file_content")
    data/demo_<i>/obs/agentview_rgb    (T, h, w, 3) uint8  raw `agentview_image` (OpenGL rows)
    data/demo_<i>/obs/eye_in_hand_rgb  (T, h, w, 3) uint8  raw `robot0_eye_in_hand_image`
    data/demo_<i>/obs/ee_states        (T, 6)  end-effector position + axis-angle
    data/demo_<i>/obs/gripper_states   (T, 2)  gripper joint positions
    data/demo_<i>/obs/joint_states     (T, 7)  arm joint positions
    data/demo_<i>/actions              (T, 7)  delta end-effector pose + gripper, in [-1, 1]
    data/demo_<i>/states               (T, D)  flattened MuJoCo states (states[0]: the demo's start)
    data/demo_<i>/rewards, dones       (T,)

`LiberoHDF5Reader` names the cameras as the env does (`agentview`, `robot0_eye_in_hand`), makes the
state `ee_states` + `gripper_states` (8-d, the same vector `LiberoEnv` observes) and turns the frames
upright with `LIBERO_FLIP` (rows reversed, as `robot_dift.sim.robosuite_base.upright` does in the
env), so a policy trained on the files sees at evaluation what it saw in training. The registry
probes for this layout before the generic robomimic reader, so `open_dataset(path)` (what Stage II
calls) picks it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from robot_dift.data.base import FlipMode
from robot_dift.data.hdf5 import RobomimicHDF5Reader, is_hdf5_file

# camera name (as the env and the policy call it) -> obs key in LIBERO's files
LIBERO_CAMERAS: dict[str, str] = {"agentview": "agentview_rgb", "robot0_eye_in_hand": "eye_in_hand_rgb"}
LIBERO_STATE_KEYS: tuple[str, ...] = ("ee_states", "gripper_states")  # (T, 6) + (T, 2) -> 8-d state
LIBERO_STATE_DIM = 8
# The files hold the env's raw frames (OpenGL rows, bottom first): reversing the rows makes them
# upright. This is the one orientation rule for LIBERO, shared with the env adapter.
LIBERO_FLIP: FlipMode = "vertical"


def is_libero_hdf5(path: Path) -> bool:
    """True for a robomimic HDF5 file in LIBERO's layout (its camera keys under data/demo_*/obs)."""
    if not is_hdf5_file(path):
        return False
    import h5py  # lazy: heavy dependency (h5py)

    try:
        with h5py.File(path, "r") as f:
            data = f.get("data")
            if not isinstance(data, h5py.Group):
                return False
            for name in data:
                obs = data[name].get("obs") if isinstance(data[name], h5py.Group) else None
                if isinstance(obs, h5py.Group):
                    return all(key in obs for key in LIBERO_CAMERAS.values())
    except OSError:
        return False
    return False


def libero_file_info(path: str | os.PathLike) -> dict:
    """The file's `problem_info` (problem name, language instruction) and BDDL file name, if present."""
    import h5py  # lazy: heavy dependency (h5py)

    with h5py.File(path, "r") as f:
        attrs = f["data"].attrs
        info = {}
        for key in ("problem_info", "env_args"):
            if key in attrs:
                value = attrs[key]
                info[key] = json.loads(value.decode() if isinstance(value, bytes) else str(value))
        if "bddl_file_name" in attrs:
            value = attrs["bddl_file_name"]
            info["bddl_file_name"] = value.decode() if isinstance(value, bytes) else str(value)
    return info


class LiberoHDF5Reader(RobomimicHDF5Reader):
    """A LIBERO demonstration file with the env's camera names, state and orientation.

    Keyword arguments override the LIBERO defaults (`cameras=LIBERO_CAMERAS`,
    `state_keys=LIBERO_STATE_KEYS`, `flip=LIBERO_FLIP`) and go to `RobomimicHDF5Reader`; the
    language instruction comes from `data.attrs["problem_info"]`."""

    def __init__(self, path: str | os.PathLike, **kwargs) -> None:
        kwargs.setdefault("cameras", dict(LIBERO_CAMERAS))
        kwargs.setdefault("state_keys", LIBERO_STATE_KEYS)
        kwargs.setdefault("flip", LIBERO_FLIP)
        super().__init__(path, **kwargs)
