"""Checkpoint files, pinned by their bytes: a local path, or a hub id's file downloaded once into the hub cache; and
their tensors read (``read_state_dict``) or only their names and shapes (``checkpoint_shapes``: a ``.safetensors``
header alone, no tensor data, so a run refuses a wrong checkpoint in well under a second).

Torch-free at import, so options are checked and teachers resolved before torch is imported.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from featcache.cache import cache_dir
from featcache.errors import TeacherError

if TYPE_CHECKING:  # a .pt checkpoint is read with torch; a .safetensors header without it
    import torch

__all__ = [
    "HUB_CHECKPOINT_FILE",
    "checkpoint_path",
    "checkpoint_shapes",
    "file_sha256",
    "hub_checkpoint",
    "pinned_sha256",
    "read_state_dict",
]

HUB_CHECKPOINT_FILE = "model.safetensors"  # the weights file of a hub repository (VGGT's, Pi3's)
_HUB_ID = re.compile(r"^[\w.-]+/[\w.-]+$")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
CHECKPOINT_SUFFIXES = (".safetensors", ".pt", ".pth", ".ckpt", ".bin")
_MEMO_LOCK = threading.Lock()


def file_sha256(path: str | Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _memo_file() -> Path:
    """Where checkpoint digests are remembered: in featcache's cache folder."""
    return cache_dir() / "checkpoint-sha256.json"


def pinned_sha256(path: str | Path) -> str:
    """The sha256 of a checkpoint file, hashed once per version of the file.

    A file in the Hugging Face cache is a link to a blob named by its sha256 (for weights, which the hub stores with
    Git LFS): that name is the digest. Any other file is hashed once and its digest remembered with the file's
    (size, mtime_ns, inode, device); a file rewritten, replaced or touched since is hashed again.
    """
    real = Path(path).resolve()
    if real.parent.name == "blobs" and _SHA256.match(real.name):
        return real.name
    stat = real.stat()
    version = [stat.st_size, stat.st_mtime_ns, stat.st_ino, stat.st_dev]
    memo_file = _memo_file()
    with _MEMO_LOCK:
        try:
            memo = json.loads(memo_file.read_text())
        except (OSError, ValueError):
            memo = {}
        known = memo.get(str(real)) if isinstance(memo, dict) else None
        if isinstance(known, dict) and known.get("version") == version and _SHA256.match(str(known.get("sha256"))):
            return known["sha256"]
        digest = file_sha256(real)
        memo = memo if isinstance(memo, dict) else {}
        memo[str(real)] = {"version": version, "sha256": digest}
        try:  # a cache: where it cannot be written, the next run hashes again
            memo_file.parent.mkdir(parents=True, exist_ok=True)
            temp = memo_file.with_name(f"{memo_file.name}.{os.getpid()}.tmp")
            temp.write_text(json.dumps(memo, indent=1, sort_keys=True))
            os.replace(temp, memo_file)
        except OSError:
            pass
        return digest


def hub_checkpoint(repo_id: str, filename: str = HUB_CHECKPOINT_FILE) -> Path:
    """``model.safetensors`` of hub repo ``repo_id``, downloaded once into the Hugging Face cache (``HF_HUB_CACHE``)
    and found there afterwards, offline too (``HF_HUB_OFFLINE=1``). Only complete files ever reach the cache."""
    from huggingface_hub import constants, get_hf_file_metadata, hf_hub_download, hf_hub_url, try_to_load_from_cache

    from featcache.hub import download_command, explain, one_line, route_hub_logs

    route_hub_logs()
    try:
        if not constants.HF_HUB_OFFLINE and not isinstance(try_to_load_from_cache(repo_id, filename), str):
            # One request first: a hub that fails says so at once, as for a dataset, instead of after
            # hf_hub_download's retries (half a minute); a checkpoint already cached is left to those retries, which
            # fall back on it.
            get_hf_file_metadata(hf_hub_url(repo_id, filename))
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
    # A name that looks like a file is one: VGGT-1B/model.safetensors is a missing file, not a hub repository.
    if isinstance(weights, str) and _HUB_ID.match(weights) and path.suffix not in CHECKPOINT_SUFFIXES:
        return hub_checkpoint(weights, hub_filename)
    raise TeacherError(f"teacher weights not found: {weights} (no such file)")


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A ``.safetensors`` file or a pickled ``.pt``/``.pth`` state dict (a ``{"model": ...}`` wrapper too), on the
    CPU."""
    import torch

    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(path)
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:
        raise TeacherError(f"cannot read teacher weights {path}: {err}") from err
    if isinstance(state, Mapping) and isinstance(state.get("model"), Mapping):
        state = state["model"]
    if not isinstance(state, Mapping):
        raise TeacherError(f"teacher weights {path} do not hold a state dict")
    return dict(state)


def checkpoint_shapes(path: str | Path) -> dict[str, tuple[int, ...]]:
    """Each tensor's name and shape: a safetensors header, or (``.pt``/``.pth``) the memory-mapped state dict."""
    path = Path(path)
    if path.suffix != ".safetensors":
        return {k: tuple(v.shape) for k, v in read_state_dict(path).items()}
    from safetensors import safe_open

    try:
        with safe_open(path, framework="numpy") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as err:  # safetensors reports a bad header in several ways
        raise TeacherError(f"cannot read teacher weights {path}: {err}") from err
