"""Rollout videos: camera views side by side, H.264 MP4 through PyAV, written atomically."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from robot_dift.io_utils import atomic_file


def tile_views(images: dict[str, np.ndarray], cameras: Sequence[str]) -> np.ndarray:
    """(h, V * w, 3) uint8: the views of one step side by side, in `cameras` order."""
    return np.concatenate([images[cam] for cam in cameras], axis=1)


def write_mp4(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 20, crf: int = 23) -> Path:
    """Encode (h, w, 3) uint8 frames as H.264 (yuv420p) at `fps`; odd sizes are padded by one pixel."""
    import av  # lazy: heavy dependency (PyAV)

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2  # yuv420p needs even sides
    with atomic_file(path, keep_suffix=True, fsync=False) as tmp, av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps, options={"crf": str(crf)})
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        for frame in frames:
            if frame.shape[:2] != (h, w) or frame.dtype != np.uint8:
                raise ValueError(
                    f"video frames must all be ({h}, {w}, 3) uint8; got {frame.shape} {frame.dtype}"
                )
            if (ph, pw) != (h, w):
                frame = np.pad(frame, ((0, ph - h), (0, pw - w), (0, 0)))
            for packet in stream.encode(
                av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            ):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path
