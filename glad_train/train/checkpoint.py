"""Checkpoints: one folder per step under ``OUT/checkpoints``, written beside and renamed into place.

A checkpoint folder is a UniVLA checkpoint that UniVLA's own code loads (``config.json``, ``model.safetensors`` or
``model-0000k-of-0000n.safetensors`` with ``model.safetensors.index.json``: ``save_univla``), plus GLaD's alignment
MLP in ``alignment.safetensors`` and the training state in ``state.pt``, which neither UniVLA nor
``--init-from`` reads.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from glad_train.config import RESUME_SAFE_FIELDS, PretrainConfig
from glad_train.errors import CheckpointError
from glad_train.model.univla import UniVLA, save_univla

__all__ = ["ALIGNMENT_FILE", "CHECKPOINT_FILE", "check_resumable", "checkpoint_dir", "load_alignment",
           "load_checkpoint", "resolve_resume", "save_checkpoint"]

CHECKPOINT_FILE = "state.pt"  # optimizer, scheduler, step, data position, RNG, config
ALIGNMENT_FILE = "alignment.safetensors"
CHECKPOINT_FORMAT = 2  # 2: the student in UniVLA's Hugging Face layout beside state.pt (1: all in state.pt)


def checkpoint_dir(out: str | Path, step: int) -> Path:
    return Path(out) / "checkpoints" / f"step_{step:08d}"


def save_checkpoint(out: str | Path, step: int, student: UniVLA, alignment: nn.Module, state: dict[str, Any]
                    ) -> Path:
    """Write the checkpoint of ``step``: the student, the alignment MLP, and ``state`` (all but the weights)."""
    final = checkpoint_dir(out, step)
    staging = final.with_name(f".{final.name}.writing")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    save_univla(student, staging)
    weights = {key: value.detach().to("cpu").contiguous() for key, value in alignment.state_dict().items()}
    save_file(weights, staging / ALIGNMENT_FILE, metadata={"format": "pt"})
    torch.save(state | {"format": CHECKPOINT_FORMAT}, staging / CHECKPOINT_FILE)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(staging, final)
    return final


def resolve_resume(resume: str, out: str | Path) -> Path:
    """``latest`` → the newest checkpoint under ``out``; otherwise the folder (or its ``state.pt``) given."""
    if resume == "latest":
        found = sorted((Path(out) / "checkpoints").glob("step_*/" + CHECKPOINT_FILE))
        if not found:
            raise CheckpointError(f"--resume latest: no checkpoint under {Path(out) / 'checkpoints'}")
        return found[-1].parent
    path = Path(resume)
    path = path.parent if path.name == CHECKPOINT_FILE else path
    if not (path / CHECKPOINT_FILE).is_file():
        raise CheckpointError(f"--resume {resume}: no {CHECKPOINT_FILE} in {path}")
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The training state of the checkpoint folder ``path`` (its weights: ``load_univla``, ``load_alignment``)."""
    file = Path(path) / CHECKPOINT_FILE
    try:
        # Our own files: they hold RNG states (numpy arrays, tuples), which the weights-only loader refuses.
        payload = torch.load(file, map_location=map_location, weights_only=False)
    except Exception as err:  # torch raises several kinds for a truncated or foreign file
        raise CheckpointError(f"cannot read checkpoint {file}: {err}") from err
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{file} has checkpoint format {payload.get('format')}; expected {CHECKPOINT_FORMAT}")
    return payload


def load_alignment(path: str | Path) -> dict[str, torch.Tensor]:
    file = Path(path) / ALIGNMENT_FILE
    try:
        return load_file(file)
    except (OSError, RuntimeError) as err:  # missing, truncated, or not safetensors
        raise CheckpointError(f"cannot read {file}: {err}") from err


def check_resumable(saved: dict[str, Any], config: PretrainConfig) -> None:
    """Refuse to resume a checkpoint written with settings that change what is computed."""
    wanted = config.to_dict()
    differences = [
        f"{k}: checkpoint {saved.get(k)!r}, now {wanted[k]!r}"
        for k in wanted
        if k not in RESUME_SAFE_FIELDS and saved.get(k) != wanted[k]
    ]
    if differences:
        raise CheckpointError("cannot resume with other settings than the checkpoint's: " + "; ".join(differences))
