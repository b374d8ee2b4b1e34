"""Fingerprints: a stable digest of what a dataset (or any JSON-serialisable description) is made of."""

from __future__ import annotations

import hashlib
import json
from typing import Any

__all__ = ["fingerprint"]


def fingerprint(data: Any) -> str:
    """A stable sha256 of JSON-serialisable data (key order does not matter)."""
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()
