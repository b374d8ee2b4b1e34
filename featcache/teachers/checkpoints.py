"""Checkpoint files, pinned by their bytes: a local path, or a hub id's file downloaded once into the hub cache.

Torch-free, so options are checked and teachers resolved before torch is imported.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from featcache.errors import TeacherError

__all__ = ["HUB_CHECKPOINT_FILE", "checkpoint_path", "file_sha256", "hub_checkpoint"]

HUB_CHECKPOINT_FILE = "model.safetensors"  # VGGT's (facebook/VGGT-1B)
_HUB_ID = re.compile(r"^[\w.-]+/[\w.-]+$")


def file_sha256(path: str | Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def hub_checkpoint(repo_id: str, filename: str = HUB_CHECKPOINT_FILE) -> Path:
    """``model.safetensors`` of hub repo ``repo_id``, downloaded once into the Hugging Face cache (``HF_HUB_CACHE``)
    and found there afterwards, offline too (``HF_HUB_OFFLINE=1``). Only complete files ever reach the cache."""
    from huggingface_hub import hf_hub_download

    from featcache.hub import download_command, explain, one_line

    try:
        return Path(hf_hub_download(repo_id, filename))
    except Exception as err:  # the hub's errors are many; the user needs one line
        command = download_command(repo_id, "model", filename=filename)
        message = explain(err, repo_id, "model", f"teacher checkpoint {repo_id}", command)
        raise TeacherError(message or f"cannot download {filename} of {repo_id}: {one_line(err)}") from err


def checkpoint_path(weights: str | Path, hub_filename: str = HUB_CHECKPOINT_FILE) -> Path:
    """The checkpoint file ``weights`` names, absolute: a local file, or a hub id's cached ``hub_filename``
    (VGGT's ``model.safetensors``).

    Symlinks stay as named: the format is told by the name's suffix, and the hub cache links each file to a blob
    named by its hash alone."""
    path = Path(weights)
    if path.exists():
        return path.absolute()
    if isinstance(weights, str) and _HUB_ID.match(weights):
        return hub_checkpoint(weights, hub_filename)
    raise TeacherError(f"teacher weights not found: {weights}")
