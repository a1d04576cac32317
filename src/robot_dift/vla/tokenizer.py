"""OpenVLA's action tokenizer and action normalisation, and the tiny preset's text tokenizer.

Action tokenizer (prismatic/vla/action_tokenizer.py, unchanged):

    edges   = linspace(-1, 1, 256)                  # "256 bins": 256 edges, 255 bin centres
    centres = (edges[:-1] + edges[1:]) / 2
    encode: a -> clip(a, -1, 1) -> b = digitize(a, edges) in 1..256 -> token id = vocab_size - b
    decode: id -> b = vocab_size - id -> index clip(b - 1, 0, 254) -> centres[index]

`vocab_size` is the text tokenizer's base vocabulary (Llama-2: 32000, without the added `<PAD>`),
so actions use its last 256 ids (31744 .. 31999 for Llama-2). digitize puts a = 1.0 in b = 256,
whose centre index 255 is clipped to 254: the top edge decodes to the last centre, as in OpenVLA.

Normalisation (OpenVLA's BOUNDS_Q99, per dataset):

    normalise:   x' = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)   where mask, else x
    unnormalise: x  = 0.5 (x' + 1) (q99 - q01) + q01                      where mask, else x'

`mask` is False for the gripper dimension(s): their values pass through unnormalised (and are
then clipped to [-1, 1] by the tokenizer), as OpenVLA's datasets configure it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

N_BINS = 256
MIN_ACTION, MAX_ACTION = -1.0, 1.0
NORM_EPS = 1e-8  # OpenVLA's denominator epsilon


class ActionTokenizer:
    """Actions in [-1, 1] <-> the last `n_bins` token ids of a vocabulary of `vocab_size`."""

    def __init__(self, vocab_size: int, n_bins: int = N_BINS):
        if n_bins < 2 or vocab_size <= n_bins:
            raise ValueError(f"need 2 <= n_bins < vocab_size; got {n_bins=}, {vocab_size=}")
        self.vocab_size, self.n_bins = int(vocab_size), int(n_bins)
        self.edges = np.linspace(MIN_ACTION, MAX_ACTION, self.n_bins)  # (n_bins,)
        self.centres = (self.edges[:-1] + self.edges[1:]) / 2.0  # (n_bins - 1,)

    @property
    def first_id(self) -> int:
        """The smallest action token id (vocab_size - n_bins)."""
        return self.vocab_size - self.n_bins

    def bins(self, actions: np.ndarray | torch.Tensor) -> np.ndarray:
        """(..., Da) actions -> (..., Da) bin numbers 1..n_bins (np.digitize of the clipped values)."""
        a = np.clip(np.asarray(actions, dtype=np.float64), MIN_ACTION, MAX_ACTION)
        return np.digitize(a, self.edges)

    def encode(self, actions: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(..., Da) normalised actions -> (..., Da) int64 token ids in [vocab_size - n_bins, vocab_size)."""
        return torch.as_tensor(self.vocab_size - self.bins(actions), dtype=torch.long)

    def decode(self, ids: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(..., Da) token ids -> (..., Da) float32 bin centres in [-1, 1]."""
        ids = np.asarray(torch.as_tensor(ids).cpu(), dtype=np.int64)
        index = np.clip(self.vocab_size - ids - 1, 0, len(self.centres) - 1)
        return torch.as_tensor(self.centres[index], dtype=torch.float32)

    def is_action(self, ids: torch.Tensor) -> torch.Tensor:
        return (ids >= self.first_id) & (ids < self.vocab_size)


@dataclass(frozen=True)
class ActionNormalizer:
    """Per-dimension q01 / q99 bounds and the mask of normalised dimensions (False: the gripper)."""

    q01: tuple[float, ...]
    q99: tuple[float, ...]
    mask: tuple[bool, ...]

    def __post_init__(self):
        object.__setattr__(self, "q01", tuple(float(v) for v in self.q01))
        object.__setattr__(self, "q99", tuple(float(v) for v in self.q99))
        object.__setattr__(self, "mask", tuple(bool(v) for v in self.mask))
        if not (len(self.q01) == len(self.q99) == len(self.mask)) or not self.q01:
            raise ValueError(
                f"q01, q99 and mask must have one entry per action dimension; got {len(self.q01)}, "
                f"{len(self.q99)}, {len(self.mask)}"
            )
        bad = [i for i, (lo, hi) in enumerate(zip(self.q01, self.q99, strict=True)) if not lo <= hi]
        if bad:
            raise ValueError(f"q01 > q99 in action dimension(s) {bad}: q01={self.q01}, q99={self.q99}")

    @property
    def dim(self) -> int:
        return len(self.q01)

    @classmethod
    def from_actions(cls, actions: np.ndarray, gripper_dims: Sequence[int] = ()) -> ActionNormalizer:
        """Bounds of (N, Da) raw actions: their 1st / 99th percentiles; `gripper_dims` unnormalised."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2 or not len(actions):
            raise ValueError(f"actions must be (N, Da) with N >= 1; got shape {actions.shape}")
        d = actions.shape[1]
        bad = [g for g in gripper_dims if not -d <= g < d]
        if bad:
            raise ValueError(f"gripper_dims {bad} out of range for action dimension {d}")
        mask = np.ones(d, dtype=bool)
        mask[list(gripper_dims)] = False
        q01, q99 = np.quantile(actions, 0.01, axis=0), np.quantile(actions, 0.99, axis=0)
        return cls(tuple(q01), tuple(q99), tuple(mask))

    def _arrays(self, like: torch.Tensor):
        kw = {"dtype": torch.float64 if like.dtype == torch.float64 else torch.float32, "device": like.device}
        return (
            torch.tensor(self.q01, **kw),
            torch.tensor(self.q99, **kw),
            torch.tensor(self.mask, device=like.device),
        )

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"actions have dimension {x.shape[-1]}; the normaliser was fitted on {self.dim}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        lo, hi, mask = self._arrays(x)
        y = (2 * (x - lo) / (hi - lo + NORM_EPS) - 1).clamp(-1, 1)
        return torch.where(mask, y, x)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        self._check(y)
        lo, hi, mask = self._arrays(y)
        return torch.where(mask, 0.5 * (y + 1) * (hi - lo) + lo, y)

    def to_dict(self) -> dict:
        """OpenVLA's `norm_stats[key]["action"]` layout (q01, q99, mask)."""
        return {"q01": list(self.q01), "q99": list(self.q99), "mask": list(self.mask)}

    @classmethod
    def from_dict(cls, data: dict) -> ActionNormalizer:
        missing = [k for k in ("q01", "q99") if k not in data]
        if missing:
            raise ValueError(f"action statistics lack {missing}; have {sorted(data)}")
        return cls(data["q01"], data["q99"], data.get("mask", [True] * len(data["q01"])))


# -- the tiny preset's text tokenizer ----------------------------------------------------------------
BOS, EOS, UNK, PAD = "<s>", "</s>", "<unk>", "<PAD>"


def build_tiny_tokenizer(n_action_tokens: int = N_BINS):
    """A byte-level BPE tokenizer (no merges: one token per byte) built with `tokenizers`, laid out
    like Llama-2's for OpenVLA's purposes: <unk>=0, <s>=1, </s>=2, then the 256 bytes, then
    `n_action_tokens` reserved tokens, which are the base vocabulary's last ids (the action ids).
    `<PAD>` is not part of it: `VLA` adds it as Prismatic does. Returns a PreTrainedTokenizerFast."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors  # lazy: heavy dependency
    from transformers import PreTrainedTokenizerFast  # lazy: heavy dependency (transformers)

    byte_tokens = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {UNK: 0, BOS: 1, EOS: 2}
    for tok in byte_tokens:
        vocab[tok] = len(vocab)
    for i in range(n_action_tokens):
        vocab[f"<act_{i}>"] = len(vocab)
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token=UNK))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.TemplateProcessing(single=f"{BOS} $A", special_tokens=[(BOS, vocab[BOS])])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token=BOS, eos_token=EOS, unk_token=UNK, model_max_length=4096
    )


def load_text_tokenizer(path: str | os.PathLike):
    from transformers import AutoTokenizer  # lazy: heavy dependency (transformers)

    return AutoTokenizer.from_pretrained(str(path))


def read_norm_stats(path: str | os.PathLike) -> dict:
    return json.loads(Path(path).read_text())
