"""Loading the aggregator from a checkpoint in the published VGGT layout."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.fit import fit_problems
from featcache.teachers.vggt.aggregator import Aggregator
from featcache.teachers.vggt.config import VGGTConfig

__all__ = [
    "check_weights",
    "checkpoint_path",
    "file_sha256",
    "hub_checkpoint",
    "load_aggregator",
    "random_aggregator",
    "read_state_dict",
]

PREFIX = "aggregator."
HUB_CHECKPOINT_FILE = "model.safetensors"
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


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A ``.safetensors`` file or a pickled ``.pt``/``.pth`` state dict, on the CPU."""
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


def _check_fits(model: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    ours = {k: v for k, v in state.items() if k.startswith(PREFIX)}
    if not ours:
        raise WeightsMismatchError(f"{source} holds no '{PREFIX}*' keys: not a VGGT checkpoint")
    expected = {PREFIX + k: tuple(v.shape) for k, v in model.state_dict().items()}
    problems = fit_problems(expected, ours)
    if problems:
        raise WeightsMismatchError(f"{source} does not fit the teacher config: " + "; ".join(problems))
    return {k[len(PREFIX) :]: v for k, v in ours.items()}


def _tensor_shapes(path: Path) -> dict[str, torch.Tensor]:
    """Keys and shapes of a checkpoint as meta tensors, without reading its data where the format allows."""
    if path.suffix == ".safetensors":
        from safetensors import safe_open

        try:
            with safe_open(path, framework="pt") as f:
                return {k: torch.empty(f.get_slice(k).get_shape(), device="meta") for k in f.keys()}
        except Exception as err:  # safetensors reports a bad header in several ways
            raise TeacherError(f"cannot read teacher weights {path}: {err}") from err
    return read_state_dict(path)


def check_weights(path: str | Path, config: VGGTConfig) -> None:
    """Refuse, before any work starts, a checkpoint that does not fit ``config``."""
    path = Path(path)
    with torch.device("meta"):
        model = Aggregator(config)
    _check_fits(model, _tensor_shapes(path), str(path))


def load_aggregator(weights: str | Path | Mapping[str, torch.Tensor], config: VGGTConfig) -> Aggregator:
    """The aggregator of a VGGT checkpoint, in eval mode; head keys are ignored, aggregator keys loaded strictly.

    ``weights``: a local ``.safetensors``/``.pt`` file, a state dict, or a hub id such as ``facebook/VGGT-1B``.
    The returned module's ``weights_sha256`` records the file's checksum (``None`` for an in-memory state dict).
    """
    sha256 = None
    if isinstance(weights, Mapping):
        state, source = weights, "the state dict"
    else:
        path = checkpoint_path(weights)
        state, source, sha256 = read_state_dict(path), str(path), file_sha256(path)
    with torch.device("meta"):
        model = Aggregator(config)
    tensors = _check_fits(model, state, source)
    model.load_state_dict({k: v.float() for k, v in tensors.items()}, strict=True, assign=True)
    model.weights_sha256 = sha256
    return model.eval().requires_grad_(False)


def random_aggregator(config: VGGTConfig, seed: int = 0) -> Aggregator:
    """A random-weight aggregator (demos and tests only: its features mean nothing)."""
    generator_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        model = Aggregator(config)
    finally:
        torch.random.set_rng_state(generator_state)
    model.weights_sha256 = None
    return model.eval().requires_grad_(False)
