"""Episode records on disk: one JSON line per finished episode, fsynced; resumes read them back.

episodes.jsonl            one record per (task, episode), appended with flush + fsync
episodes.rank<r>.jsonl    per-rank records under accelerate / torchrun (rank 0 merges them)
eval_config.json          the settings a resume must match (`EvalConfig.FINGERPRINT`)
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from robot_dift.io_utils import write_bytes_atomic, write_json_atomic

RECORDS = "episodes.jsonl"
CONFIG = "eval_config.json"


def _repair_jsonl(path: Path) -> None:
    """Drop a half-written last line (a crash between write and newline) before appending."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        write_bytes_atomic(path, data[: data.rfind(b"\n") + 1], fsync=False)
        print(f"eval: dropped a half-written record at the end of {path}", file=sys.stderr)


def read_records(out_dir: Path) -> list[dict]:
    """All episode records in `out_dir` (episodes.jsonl and per-rank files), first of each key kept."""
    records, seen = [], set()
    for path in [out_dir / RECORDS, *sorted(out_dir.glob("episodes.rank*.jsonl"))]:
        if not path.exists():
            continue
        lines = path.read_text().splitlines()
        for lineno, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as err:
                if lineno == len(lines):  # torn final line; _repair_jsonl removes it before appending
                    continue
                raise ValueError(f"corrupt episode record at {path}:{lineno}: {err}") from None
            key = (rec["task"], rec["episode"])
            if key not in seen:
                seen.add(key)
                records.append(rec)
    return records


class RecordWriter:
    """Appends one JSON line per episode, flushed and fsynced so a crash loses nothing written."""

    def __init__(self, path: Path):
        _repair_jsonl(path)
        self.path = path
        self._f = open(path, "a", encoding="utf-8")

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def check_config(out_dir: Path, config, write: bool) -> None:
    want = {k: getattr(config, k) for k in config.FINGERPRINT}
    path = out_dir / CONFIG
    if path.exists():
        have = json.loads(path.read_text())
        diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
        if diff:
            changes = ", ".join(f"{k}: on disk {a!r} vs now {b!r}" for k, (a, b) in diff.items())
            raise ValueError(
                f"{out_dir} holds an evaluation with other settings ({changes}); use another --out "
                f"or the original settings to resume"
            )
    elif write:
        write_json_atomic(path, want)
