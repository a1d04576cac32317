"""Atomic writes: a reader never sees a half-written file or folder, and a crash loses nothing old.

Every helper writes a temporary sibling of the target (same folder, so the rename is atomic):
`.NAME.tmp-PID` (a hidden name that no `*.json` / `*.hdf5` glob of the folder picks up), removed
again if the write fails, then renamed onto the target. Files are fsynced before the rename unless
the caller passes `fsync=False` (hot paths: cache entries, demo shards, logs rewritten in place).
Folders: `atomic_dir` (write into a temporary folder) and `publish_dir` (rename a finished one).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path


def tmp_sibling(path: Path, keep_suffix: bool = False) -> Path:
    """`.NAME.tmp-PID` beside `path`; with `keep_suffix`, `.STEM.tmp-PID.SUFFIX`."""
    if keep_suffix:
        return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, *, keep_suffix: bool = False, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary sibling path to write; on success it is fsynced and renamed onto `path`.

    `keep_suffix=True` keeps `path`'s suffix on the temporary name, for writers that choose the
    format by it (PyAV containers, matplotlib without `format=`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path, keep_suffix)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> None:
    with atomic_file(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = True) -> None:
    """Write a text file atomically (temporary sibling, fsync, rename)."""
    with atomic_file(path, fsync=fsync) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: str | os.PathLike, data, indent: int = 2, *, fsync: bool = True) -> None:
    """`json.dump(data, indent=indent, default=str)` into `path` atomically."""
    write_text_atomic(path, json.dumps(data, indent=indent, default=str), fsync=fsync)


def save_torch_atomic(obj, path: str | os.PathLike) -> None:
    """`torch.save` into `path` atomically (fsynced)."""
    import torch  # heavy: this module is imported by the light config / CLI modules

    with atomic_file(path) as tmp:
        torch.save(obj, tmp)


def save_safetensors_atomic(
    tensors: Mapping, path: str | os.PathLike, metadata: dict[str, str] | None = None, *, fsync: bool = True
) -> None:
    """`safetensors.torch.save_file` into `path` atomically."""
    from safetensors.torch import save_file  # heavy: imports torch (see save_torch_atomic)

    with atomic_file(path, fsync=fsync) as tmp:
        save_file(dict(tensors), str(tmp), metadata=metadata)


def publish_dir(tmp: str | os.PathLike, path: str | os.PathLike, *, replace: bool = True) -> bool:
    """Rename the finished folder `tmp` onto its sibling `path`; returns whether it was published.

    replace=True: an existing `path` is moved aside first (`.NAME.old-PID`) and removed last, so
    `path` always names a complete folder. replace=False: an existing non-empty `path` wins (another
    process published the same content first) and `tmp` is removed."""
    tmp, path = Path(tmp), Path(path)
    if not replace:
        try:
            os.replace(tmp, path)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            return False
        return True
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    return True


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, replace: bool = True) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it is published onto `path` (`publish_dir`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    publish_dir(tmp, path, replace=replace)
