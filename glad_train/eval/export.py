"""A post-trained export as the evaluation reads it: what UniVLA's evaluation loads from the folder (the merged model,
``action_decoder.pt``, ``dataset_statistics.json``, the tokenizer), and what the run that wrote it recorded (its
image augmentation, its tokenizer's fingerprint, its action window) in ``state.pt``.

A folder that UniVLA itself wrote has no ``state.pt``: it is read with UniVLA's defaults (the centre crop on, the
tokenizer from the folder)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from featcache import checksum_file
from glad_train.data.tokens import UniVLATokenizer, load_tokenizer
from glad_train.eval.errors import EvalConfigError

__all__ = ["PolicyExport", "Statistics", "read_export"]

DECODER_FILE = "action_decoder.pt"
STATISTICS_FILE = "dataset_statistics.json"
RUN_STATE_FILE = "state.pt"  # the training run's state beside its export (glad_train.train.checkpoint)
MANIFEST_FILE = "manifest.json"
TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model")
_DIGESTED = ("config.json", "model.safetensors", "model.safetensors.index.json", DECODER_FILE, STATISTICS_FILE)


@dataclass(frozen=True)
class Statistics:
    """The unnormalisation of one statistics key: ``q01``/``q99`` where ``mask``."""

    key: str
    q01: np.ndarray
    q99: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True)
class PolicyExport:
    folder: Path
    digest: str  # sha256 of what decides the policy's actions: its manifest, or its weights and statistics
    trained_with_augmentation: bool  # UniVLA's centre crop at evaluation follows it
    window: int
    tokenizer: UniVLATokenizer
    statistics: dict[str, Any]

    def statistics_for(self, suite: str, base_suite: str) -> Statistics:
        """The statistics UniVLA's evaluation unnormalises with: under the suite's key, or ``<suite>_no_noops``;
        a LIBERO-PRO variant falls back to its base suite's; a file of one key is that key's."""
        candidates = [suite, f"{suite}_no_noops", base_suite, f"{base_suite}_no_noops"]
        key = next((k for k in candidates if k in self.statistics), None)
        if key is None and len(self.statistics) == 1:
            key = next(iter(self.statistics))
        if key is None:
            raise EvalConfigError(f"{self.folder / STATISTICS_FILE} holds statistics for {sorted(self.statistics)}, "
                                  f"none for {suite} (looked up as UniVLA's evaluation does: {', '.join(candidates)})")
        action = self.statistics[key]["action"]
        return Statistics(key, np.asarray(action["q01"], dtype=np.float64),
                          np.asarray(action["q99"], dtype=np.float64),
                          np.asarray(action.get("mask", [True] * len(action["q01"])), dtype=bool))  # fmt: skip


def _digest(folder: Path) -> str:
    manifest = folder / MANIFEST_FILE
    if manifest.is_file():
        return checksum_file(manifest)[0]
    files = sorted({p for name in _DIGESTED for p in folder.glob(name)} | set(folder.glob("model-*.safetensors")))
    combined = hashlib.sha256("".join(f"{p.name}={checksum_file(p)[0]}\n" for p in files).encode())
    return f"sha256:{combined.hexdigest()}"


def _run_state(folder: Path) -> dict[str, Any] | None:
    path = folder / RUN_STATE_FILE
    if not path.is_file():
        return None
    try:  # the training run's own file (RNG states and config dicts: not weights-only)
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several kinds for a truncated or foreign file
        raise EvalConfigError(f"--export {folder}: cannot read {RUN_STATE_FILE}: "
                              f"{' '.join(str(err).split())}") from None


def read_export(folder: str | Path) -> PolicyExport:
    """Check that ``folder`` is a post-trained export and read what the evaluation needs besides the weights."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EvalConfigError(f"--export {folder}: no such folder")
    missing = [name for name in ("config.json", DECODER_FILE, STATISTICS_FILE) if not (folder / name).is_file()]
    if missing:
        raise EvalConfigError(f"--export {folder} lacks {', '.join(missing)}: not a post-trained export "
                              "(glad-train posttrain writes them into each checkpoint folder)")  # fmt: skip
    try:
        statistics = json.loads((folder / STATISTICS_FILE).read_text())
        for key, entry in statistics.items():
            entry["action"]["q01"], entry["action"]["q99"]  # noqa: B018
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise EvalConfigError(f"{folder / STATISTICS_FILE}: not UniVLA's dataset statistics ({err})") from None
    state = _run_state(folder)
    config = (state or {}).get("config", {})
    has_tokenizer = any((folder / name).is_file() for name in TOKENIZER_FILES)
    tokenizer = load_tokenizer(str(folder) if has_tokenizer else None)
    recorded = (state or {}).get("tokenizer")
    if recorded is not None and recorded != tokenizer.fingerprint:
        source = "its tokenizer files" if has_tokenizer else "the built-in byte tokenizer (it holds no tokenizer files)"
        raise EvalConfigError(f"--export {folder}: {source} is not the tokenizer the run trained with")
    if state is None and not has_tokenizer:
        raise EvalConfigError(f"--export {folder} holds no tokenizer ({' or '.join(TOKENIZER_FILES)}) and no "
                              f"{RUN_STATE_FILE} naming one")  # fmt: skip
    augmentation = config.get("image_aug", "univla") not in (None, "none") if state is not None else True
    return PolicyExport(folder=folder, digest=_digest(folder), trained_with_augmentation=augmentation,
                        window=int(config.get("window", 12)), tokenizer=tokenizer, statistics=statistics)  # fmt: skip
