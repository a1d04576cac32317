"""Feature files of images: the images read as an encoder takes them, the maps written byte-identically
(`robot-dift extract`, `robot_dift.diagnose.extract`, is the command that uses them)."""

from __future__ import annotations

import json
import os

import numpy as np
import torch
from safetensors.torch import save as safetensors_bytes

from robot_dift.io_utils import write_bytes_atomic


def load_images(paths: list[str], size: int) -> torch.Tensor:
    """PNG/JPEG files -> (N, 3, size, size) uint8 (RGB, bilinear resize with antialiasing)."""
    from PIL import Image, UnidentifiedImageError  # lazy: heavy dependency (Pillow)

    out = []
    for p in paths:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"image {p!r} does not exist")
        try:
            with Image.open(p) as im:
                im = im.convert("RGB").resize((size, size), Image.BILINEAR)
                out.append(torch.from_numpy(np.asarray(im).copy()).permute(2, 0, 1))
        except UnidentifiedImageError as err:
            raise ValueError(f"{p!r} is not a readable image (PNG/JPEG expected)") from err
    return torch.stack(out)


def save_safetensors_canonical(
    tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict[str, str]
) -> None:
    """Write a safetensors file whose bytes depend only on the tensors and the metadata, atomically.

    safetensors' writer emits `__metadata__` in hash-map order, which changes from run to run, so
    two runs on the same input give files with different bytes. The header JSON is rewritten here
    with sorted keys (tensor names and metadata keys) and padded with spaces to a multiple of 8
    bytes as safetensors pads it; data offsets count from the end of the header, so the data block
    is kept as it is.
    """
    blob = safetensors_bytes({k: tensors[k] for k in sorted(tensors)}, metadata=metadata)
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    write_bytes_atomic(path, len(text).to_bytes(8, "little") + text + blob[8 + n :])
