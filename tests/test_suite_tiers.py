"""The fast tier's selection (tests/conftest.py HEAVY) names tests that exist, and matches by node id."""

import re
from pathlib import Path

import conftest
import pytest

ROOT = Path(__file__).parent.parent


@pytest.mark.parametrize("entry", conftest.HEAVY)
def test_every_heavy_entry_names_an_existing_module_or_test(entry):
    path, _, name = entry.partition("::")
    assert (ROOT / path).is_file(), f"HEAVY names a missing module: {path}"
    if name:
        source = (ROOT / path).read_text()
        assert re.search(rf"^\s*def {re.escape(name)}\(", source, re.M), (
            f"HEAVY names a missing test: {entry}"
        )


def test_heavy_matches_the_module_the_test_and_its_parameters_only(monkeypatch):
    monkeypatch.setattr(conftest, "HEAVY", ("tests/test_a.py", "tests/test_b.py::test_x"))
    assert conftest._is_heavy("tests/test_a.py::test_anything[p]")
    assert conftest._is_heavy("tests/test_b.py::test_x")
    assert conftest._is_heavy("tests/test_b.py::test_x[case 1]")
    assert not conftest._is_heavy("tests/test_b.py::test_xy")
    assert not conftest._is_heavy("tests/test_a.pyc::test_y")
    assert not conftest._is_heavy("tests/test_b.py::test_y")
