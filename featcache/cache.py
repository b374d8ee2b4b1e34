"""featcache's own cache folder: what it remembers between runs to save work (checkpoint digests, RLDS episode
indices), never anything a store's correctness depends on."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir"]


def cache_dir() -> Path:
    """``$FEATCACHE_CACHE_DIR``, else ``$XDG_CACHE_HOME/featcache`` (``~/.cache/featcache``)."""
    base = os.environ.get("FEATCACHE_CACHE_DIR")
    if base is None:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "featcache"
    return Path(base)
