"""Which reader opens which dataset: a table of formats, each with a cheap probe of the path.

    reader = open_dataset("demos.hdf5")            # robomimic HDF5 (ours, RoboCasa; LIBERO's: data/libero.py)
    reader = open_dataset("droid_lerobot/")        # LeRobot v3.0 directory
    reader = open_dataset(path, format="lerobot-v3", episodes=[0, 3])   # force one; kwargs go to it
    reader = open_dataset_with_state("demos.hdf5", ("object_state",))  # state: proprio + object poses

A new format costs its reader module plus one `register_format` line below (or a call from
user code). Probes run in registration order; the first that recognises the path wins.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from robot_dift.data.base import DatasetFormatError, EpisodeReader
from robot_dift.data.hdf5 import RobomimicHDF5Reader, is_hdf5_file, why_not_hdf5
from robot_dift.data.lerobot_reader import LeRobotV3Reader, is_lerobot_dir, why_not_lerobot
from robot_dift.data.libero import LiberoHDF5Reader, is_libero_hdf5


def _no_reason(path: Path) -> str | None:
    return None


@dataclass(frozen=True)
class DatasetFormat:
    """One dataset format.

    name: what `open_dataset(..., format=name)` takes. reader: called as reader(path, **kwargs).
    probe: True when the path is in this format (cheap: a signature or a marker file, no full open).
    expects: what such a path is, for error messages. why_not: for a path meant as this format
    that the probe rejects (e.g. a truncated .hdf5), the reason; else None.
    """

    name: str
    reader: Callable[..., EpisodeReader]
    probe: Callable[[Path], bool]
    expects: str
    why_not: Callable[[Path], str | None] = _no_reason


_FORMATS: dict[str, DatasetFormat] = {}


def register_format(fmt: DatasetFormat, *, replace: bool = False) -> DatasetFormat:
    """Add a format to the table `open_dataset` consults; a name already taken needs replace=True."""
    if not isinstance(fmt.name, str) or not fmt.name:
        raise ValueError(f"a dataset format needs a non-empty name, got {fmt.name!r}")
    if fmt.name in _FORMATS and not replace:
        raise ValueError(
            f"dataset format {fmt.name!r} is already registered; pass replace=True to replace it"
        )
    _FORMATS[fmt.name] = fmt
    return fmt


def dataset_formats() -> tuple[DatasetFormat, ...]:
    """The registered formats, in probe order."""
    return tuple(_FORMATS.values())


def open_dataset(path: str | os.PathLike, format: str | None = None, **kwargs) -> EpisodeReader:
    """Open a dataset with the reader its path calls for (or the named `format`'s reader).

    Raises FileNotFoundError for a missing path, ValueError for an unknown format name, and
    DatasetFormatError for a path no registered format recognises (naming what each expects).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"dataset not found: {p}")
    if format is not None:
        if format not in _FORMATS:
            close = difflib.get_close_matches(format, list(_FORMATS), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown dataset format {format!r}; formats are {list(_FORMATS)}.{hint}")
        return _FORMATS[format].reader(p, **kwargs)
    for fmt in _FORMATS.values():
        if fmt.probe(p):
            return fmt.reader(p, **kwargs)
    expected = "; or ".join(fmt.expects for fmt in _FORMATS.values())
    reasons = [r for r in (fmt.why_not(p) for fmt in _FORMATS.values()) if r]
    raise DatasetFormatError(f"{p}: {reasons[0] if reasons else 'unsupported dataset'}; expected {expected}")


def open_dataset_with_state(path: str | os.PathLike, state_obs: Sequence[str] = ()) -> EpisodeReader:
    """`open_dataset`, with the `state_obs` observation keys appended to each step's state after the
    reader's own (ours: robot0_proprio, then e.g. object_state): the data of a policy whose encoder
    declares `state_obs` (robot_dift.encoders.registry; the oracle-state arm)."""
    reader = open_dataset(path)
    if not state_obs:
        return reader
    if not isinstance(reader, RobomimicHDF5Reader) or reader.state_keys is None:
        raise DatasetFormatError(
            f"{path}: the state {list(state_obs)} is read from robomimic HDF5 demonstrations with "
            f"proprioception (ours: obs/robot0_proprio); this one opens as {type(reader).__name__} "
            f"with state keys {getattr(reader, 'state_keys', None)}"
        )
    try:
        return type(reader)(path, state_keys=(*reader.state_keys, *state_obs))
    except DatasetFormatError as err:
        raise DatasetFormatError(
            f"{err}. Demonstrations record {list(state_obs)} with `robot-dift demos --extra-obs "
            f"{','.join(state_obs)}` (a grid does so for an arm whose encoder declares them)"
        ) from err


register_format(  # before robomimic-hdf5: LIBERO's files are robomimic HDF5 with their own names
    DatasetFormat(
        "libero-hdf5",
        LiberoHDF5Reader,
        is_libero_hdf5,
        "a LIBERO demonstration file (.hdf5 with obs/agentview_rgb and obs/eye_in_hand_rgb)",
    )
)
register_format(
    DatasetFormat(
        "robomimic-hdf5",
        RobomimicHDF5Reader,
        is_hdf5_file,
        "a robomimic HDF5 file (.hdf5: ours, LIBERO, RoboCasa)",
        why_not_hdf5,
    )
)
register_format(
    DatasetFormat(
        "lerobot-v3",
        LeRobotV3Reader,
        is_lerobot_dir,
        "a LeRobot v3.0 dataset directory (meta/info.json, data/, videos/)",
        why_not_lerobot,
    )
)
