"""Where weights come from: a local folder, or a Hugging Face Hub repository (cached locally).

    path = resolve_source("runs/stage1/backbone_ema")             # a folder: returned as it is
    path = resolve_source("facebook/dinov2-base")                  # a hub id: its local snapshot

A hub id is looked up in the local cache first (`local_files_only`), so a machine that has the
weights never touches the network; only when the cache lacks them, and the hub is not switched
off (`HF_HUB_OFFLINE=1`), is the repository downloaded - once, without retry loops. When it cannot
be had, `WeightsUnavailableError` says what is missing and how to get it.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from urllib.parse import urlparse

from robot_dift.errors import UserFacingError


class WeightsUnavailableError(UserFacingError, FileNotFoundError):
    """The weights a command needs are neither in a local folder nor obtainable from the hub."""


def is_local_path(source: str | os.PathLike) -> bool:
    """A path (it exists, or looks like one) rather than a hub id of the form `owner/name`."""
    source = str(source)
    return os.path.exists(source) or source.startswith((".", "/", "~")) or source.count("/") != 1


def hub_offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "0").strip().lower() in ("1", "true", "yes", "on")


def hub_host() -> str:
    from huggingface_hub import constants  # lazy: heavy dependency (huggingface_hub)

    return urlparse(constants.ENDPOINT).hostname or "huggingface.co"


def hub_reachable(timeout_s: float = 3.0) -> bool:
    """One TCP connection attempt to the hub endpoint (no retries): can a download even start?"""
    from huggingface_hub import constants  # lazy: heavy dependency (huggingface_hub)

    url = urlparse(constants.ENDPOINT)
    port = url.port or (443 if url.scheme == "https" else 80)
    try:
        with socket.create_connection((hub_host(), port), timeout=timeout_s):
            return True
    except OSError:
        return False


def resolve_source(
    source: str | os.PathLike,
    what: str = "weights",
    allow_patterns: list[str] | None = None,
    cache_dir: str | os.PathLike | None = None,
) -> Path:
    """A local folder for `source`: the folder itself, or the cached / downloaded hub snapshot."""
    source = str(source)
    if is_local_path(source):
        path = Path(source).expanduser()
        if not path.exists():
            raise WeightsUnavailableError(f"{what}: folder {source!r} does not exist")
        return path
    # lazy: heavy dependency (huggingface_hub)
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    kwargs = {"allow_patterns": allow_patterns, "cache_dir": str(cache_dir) if cache_dir else None}
    try:
        return Path(snapshot_download(source, local_files_only=True, **kwargs))
    except LocalEntryNotFoundError:
        pass
    if hub_offline() or not hub_reachable():
        why = "the hub is off (HF_HUB_OFFLINE=1)" if hub_offline() else f"{hub_host()} cannot be reached"
        raise WeightsUnavailableError(
            f"{what}: {source!r} is not in the local Hugging Face cache and {why}. Download it on a "
            f"connected machine (`hf download {source}`) or pass a local folder."
        )
    from huggingface_hub.utils import disable_progress_bars  # lazy: heavy dependency (huggingface_hub)

    try:
        disable_progress_bars()
        return Path(snapshot_download(source, etag_timeout=10, **kwargs))
    except Exception as err:  # network errors, missing or gated repositories
        raise WeightsUnavailableError(
            f"{what}: could not get {source!r} from the Hugging Face Hub "
            f"({type(err).__name__}: {str(err).splitlines()[0][:200]}). Pass a local folder, or download it "
            f"where the hub is reachable (`hf download {source}`)."
        ) from None
