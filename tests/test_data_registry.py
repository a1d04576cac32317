"""open_dataset's format table: probes pick the reader, errors name what each format expects."""

import ast
import inspect

import numpy as np
import pytest

import robot_dift.data.base
from robot_dift.data import (
    DatasetFormat,
    DatasetFormatError,
    Episode,
    RobomimicHDF5Reader,
    dataset_formats,
    open_dataset,
    register_format,
    registry,
    write_robomimic_hdf5,
)


@pytest.fixture
def demos(tmp_path):
    ep = Episode(
        actions=np.zeros((3, 2), np.float32),
        images={"cam": np.zeros((3, 4, 4, 3), np.uint8)},
        instruction="x",
    )
    path = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(path, [ep])
    return path


@pytest.fixture
def restore_formats():
    saved = dict(registry._FORMATS)
    yield
    registry._FORMATS.clear()
    registry._FORMATS.update(saved)


def test_base_module_imports_none_of_its_readers():
    tree = ast.parse(inspect.getsource(robot_dift.data.base))
    imported = [
        node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
    ] + [alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names]
    assert not [m for m in imported if m.startswith("robot_dift")], imported


def test_builtin_formats_in_probe_order():
    assert [f.name for f in dataset_formats()] == ["libero-hdf5", "robomimic-hdf5", "lerobot-v3"]


def test_probe_picks_reader_and_format_name_forces_one(demos):
    assert isinstance(open_dataset(demos), RobomimicHDF5Reader)
    assert isinstance(open_dataset(demos, format="robomimic-hdf5", instruction="y"), RobomimicHDF5Reader)
    with pytest.raises(
        ValueError, match=r"unknown dataset format 'robomimic'.*Did you mean 'robomimic-hdf5'"
    ):
        open_dataset(demos, format="robomimic")


def test_unrecognised_paths_name_every_expected_format(tmp_path):
    with pytest.raises(FileNotFoundError, match="dataset not found"):
        open_dataset(tmp_path / "nope.hdf5")
    notes = tmp_path / "notes.txt"
    notes.write_text("hello")
    with pytest.raises(DatasetFormatError) as err:
        open_dataset(notes)
    msg = str(err.value)
    assert msg.startswith(f"{notes}: unsupported dataset; expected ")
    assert "robomimic HDF5 file" in msg and "LeRobot v3.0 dataset directory" in msg
    with pytest.raises(DatasetFormatError, match=r"a directory without meta/info.json; expected .*LeRobot"):
        open_dataset(tmp_path)


def test_register_format_adds_a_reader_and_refuses_a_taken_name(tmp_path, demos, restore_formats):
    marker = tmp_path / "mine.demos"
    marker.write_text(str(demos))

    def reader(path, **kwargs):
        return RobomimicHDF5Reader(path.read_text(), **kwargs)

    fmt = DatasetFormat(
        "pointer", reader, lambda p: p.suffix == ".demos", "a .demos file naming an HDF5 file"
    )
    register_format(fmt)
    assert open_dataset(marker, instruction="z").instruction(0) == "z"
    with pytest.raises(ValueError, match="'pointer' is already registered"):
        register_format(fmt)
    register_format(fmt, replace=True)
    with pytest.raises(ValueError, match="non-empty name"):
        register_format(DatasetFormat("", reader, lambda p: False, "nothing"))
