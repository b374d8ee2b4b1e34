"""Checkpoints: one folder per step under ``OUT/checkpoints``, staged beside its final name, checksummed, flushed to
stable storage and renamed into place, so a folder under its final name is whole.

``step_NNNNNNNN/`` holds

* ``train/``: the model's and AdamW's tensors as ``torch.distributed.checkpoint`` writes them: each process its
  own shards (``__<rank>_0.distcp``), rank 0 the ``.metadata``; any number of processes, under any strategy,
  reads them back (the loader reshards);
* ``state.pt``: the rest of the training state: step, data position, scheduler, RNG, config, world size, the
  tokenizer's fingerprint, action-bin bounds, the split;
* ``config.json``: the student's UniVLA config, what a resumed run builds the model's layout from;
* at the end of each invocation (not for ``--checkpoint-every``'s, which would gather 30 GB on rank 0 for the 7B
  each time), the student in UniVLA's Hugging Face layout: ``model.safetensors`` or its shards and
  ``model.safetensors.index.json`` (``save_univla_state``), which UniVLA's code and ``--init-from`` read;
* ``manifest.json``, written last: every other file's size and sha256. A checkpoint is read only after every
  file is checked against it, by all processes together, each a share of the files.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch import nn
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_state_dict,
    set_state_dict,
)

from featcache import checksum_file, fsync_path
from glad_train.config import RunConfig
from glad_train.config.fields import backfilled, resume_fields
from glad_train.errors import CheckpointError
from glad_train.model import save_univla_state
from glad_train.model.univla import write_univla_config
from glad_train.model.univla.hf_io import INDEX_FILE, SINGLE_FILE
from glad_train.train.distributed import DistEnv, barrier, gather_lists

__all__ = ["CHECKPOINT_FORMAT", "MANIFEST_FILE", "STATE_FILE", "TRAIN_DIR", "Exporter", "check_resumable",
           "check_init_from", "checkpoint_dir", "export_student",
           "load_checkpoint", "load_training_state", "prune_checkpoints", "resolve_resume", "save_checkpoint",
           "verify_checkpoint"]

STATE_FILE = "state.pt"
TRAIN_DIR = "train"
MANIFEST_FILE = "manifest.json"
CHECKPOINT_FORMAT = 3  # 3: sharded training state and a manifest (2: whole optimizer in state.pt, no manifest)
_STUDENT = "student."  # GladModel's prefix of the student's state-dict keys


@contextlib.contextmanager
def _single_process_quiet() -> Iterator[None]:
    """DCP warns at every save and load without a process group that it assumes a single process: it is one."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        yield


def checkpoint_dir(out: str | Path, step: int) -> Path:
    return Path(out) / "checkpoints" / f"step_{step:08d}"


def _staging(final: Path) -> Path:
    return final.with_name(f".{final.name}.writing")


def _hashed(folder: Path, paths: list[Path]) -> list[str]:
    """Flush and checksum ``paths``: ``"relative path\tchecksum\tbytes"`` each (strings: what ranks exchange)."""
    entries = []
    for path in paths:
        fsync_path(path)  # the DCP writer flushes its shards itself; this covers the rest
        checksum, size = checksum_file(path)
        entries.append(f"{path.relative_to(folder).as_posix()}\t{checksum}\t{size}")
    return entries


def own_shard_files(folder: Path, rank: int) -> list[Path]:
    """The training-state shards rank ``rank`` wrote (DCP names them ``__<rank>_<n>.distcp``)."""
    return sorted((folder / TRAIN_DIR).glob(f"__{rank}_*.distcp"))


def _write_manifest(folder: Path, step: int, hashed: list[str]) -> None:
    """Checksum and flush every file of ``folder`` not in ``hashed`` (the ranks' own shards, hashed by each), then
    write the manifest and flush it and every directory."""
    done = {entry.split("\t")[0] for entry in hashed}
    rest = sorted(p for p in folder.rglob("*") if p.is_file() and p.relative_to(folder).as_posix() not in done)
    files: dict[str, dict[str, Any]] = {}
    for entry in sorted(hashed + _hashed(folder, rest)):
        name, checksum, size = entry.split("\t")
        files[name] = {"checksum": checksum, "bytes": int(size)}
    manifest = folder / MANIFEST_FILE
    manifest.write_text(json.dumps({"format": CHECKPOINT_FORMAT, "step": step, "files": files}, indent=1) + "\n")
    fsync_path(manifest)
    for directory in sorted({p.parent for p in folder.rglob("*")} | {folder}):
        fsync_path(directory)


@contextlib.contextmanager
def _writing(staging: Path, what: Path, final: Path) -> Iterator[None]:
    """A failed write of checkpoint ``final`` (a full disk, a file-size limit) as one line naming the file, its
    staging folder removed: nothing of it appears under its final name."""
    try:
        yield
    except (OSError, RuntimeError, CheckpointException) as err:
        shutil.rmtree(staging, ignore_errors=True)
        failed = getattr(err, "filename", None) or what
        reason = err.strerror if isinstance(err, OSError) and err.strerror else _failure_text(err)
        raise CheckpointError(f"cannot write checkpoint {final}: writing {failed} failed ({reason}); nothing of "
                              "it was kept") from err


def _failure_text(err: BaseException) -> str:
    """An error as one line: DCP's ``CheckpointException`` as each rank's failure, not its tracebacks."""
    if isinstance(err, CheckpointException):
        text = "; ".join(f"rank {rank}: {type(e).__name__}: {e}" for rank, (e, _) in sorted(err.failures.items()))
    else:
        text = str(err)
    return " ".join(text.split())


def _replace(staging: Path, final: Path) -> None:
    """Rename ``staging`` to ``final``, replacing a folder of that name (a rerun of a step) only once it is whole."""
    replaced = final.with_name(f".{final.name}.replaced")
    shutil.rmtree(replaced, ignore_errors=True)
    if final.exists():
        os.replace(final, replaced)
    os.replace(staging, final)
    fsync_path(final.parent)
    shutil.rmtree(replaced, ignore_errors=True)


Exporter = Callable[[dict[str, torch.Tensor], Path], None]


def export_student(whole: dict[str, torch.Tensor], config: dict[str, Any], folder: Path) -> None:
    """The student of a whole (gathered) model state dict, in UniVLA's Hugging Face layout."""
    student = {key[len(_STUDENT):]: value for key, value in whole.items() if key.startswith(_STUDENT)}
    save_univla_state(config, student, folder)


def save_checkpoint(out: str | Path, step: int, model: nn.Module, optimizer: torch.optim.Optimizer,
                    state: dict[str, Any], env: DistEnv, exporter: Exporter | None = None, keep: int = 0) -> Path:
    """Write the checkpoint of ``step``; every process calls it. ``state``: everything but the tensors.

    ``model`` is the model itself (FSDP-sharded or not), not a DDP wrapper, with the student as ``.student``.
    ``exporter``: also export the model, gathered whole on rank 0, into the checkpoint's folder (the recipe's
    exporter: for pretraining the student in UniVLA's Hugging Face layout); without it, the student's
    ``config.json`` alone. ``keep``: then keep only the newest ``keep`` checkpoints (0: all).
    """
    final = checkpoint_dir(out, step)
    staging = _staging(final)
    if env.is_main:
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
    barrier(env)
    model_state, optimizer_state = get_state_dict(model, optimizer)
    with _single_process_quiet(), _writing(staging, staging / TRAIN_DIR, final):
        dcp.save({"model": model_state, "optimizer": optimizer_state}, checkpoint_id=staging / TRAIN_DIR,
                 no_dist=not dist.is_initialized())
    # Each rank checksums the shards it wrote (a 7B's are ~90 GB in all): rank 0 gets the digests, not the work.
    hashed = gather_lists(_hashed(staging, own_shard_files(staging, env.rank)), env)
    whole = None
    if exporter is not None:  # collective: every rank sends its shards, rank 0 alone receives (into CPU memory)
        whole = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    if env.is_main:
        with _writing(staging, staging / STATE_FILE, final):
            torch.save(state | {"format": CHECKPOINT_FORMAT}, staging / STATE_FILE)
        if whole is not None:
            with _writing(staging, staging, final):
                exporter(whole, staging)
        with _writing(staging, staging / MANIFEST_FILE, final):
            if not (staging / "config.json").is_file():  # what a resumed run builds the model's layout from
                write_univla_config(model.student.config, staging)
            _write_manifest(staging, step, hashed)
        _replace(staging, final)
        prune_checkpoints(out, keep)
    barrier(env)  # no rank goes on (to train, or to exit) before the checkpoint is in place
    return final


def prune_checkpoints(out: str | Path, keep: int) -> list[Path]:
    """Delete all but the newest ``keep`` checkpoints (0: keep all), and what interrupted saves left behind."""
    folder = Path(out) / "checkpoints"
    removed = sorted(folder.glob(".step_*.writing")) + sorted(folder.glob(".step_*.replaced"))
    if keep:
        removed += sorted(folder.glob("step_*"))[:-keep]
    for path in removed:
        shutil.rmtree(path)
    return removed


def resolve_resume(resume: str, out: str | Path) -> Path:
    """``latest`` → the newest checkpoint under ``out``; otherwise the folder (or a file in it) given."""
    if resume == "latest":
        found = sorted((Path(out) / "checkpoints").glob("step_*"))
        if not found:
            raise CheckpointError(f"--resume latest: no checkpoint under {Path(out) / 'checkpoints'}")
        return found[-1]
    path = Path(resume)
    path = path.parent if path.is_file() else path
    if not path.is_dir():
        raise CheckpointError(f"--resume {resume}: no such checkpoint folder")
    return path


def _check_file(folder: Path, name: str, entry: dict[str, Any]) -> str | None:
    """What is wrong with file ``name`` of checkpoint ``folder`` against its manifest entry, if anything."""
    path = folder / name
    if not path.is_file():
        return f"{name} is missing"
    size = path.stat().st_size
    if size != entry["bytes"]:
        change = "truncated" if size < entry["bytes"] else "grown"
        return f"{name} is {change}: {size} bytes, {entry['bytes']} were written"
    if checksum_file(path)[0] != entry["checksum"]:
        return f"{name} differs from what was written (its sha256 is not the manifest's)"
    return None


def verify_checkpoint(folder: str | Path, env: DistEnv, advice: str = "resume from another checkpoint (--resume DIR)",
                      read: Callable[[str], bool] = lambda name: True) -> None:
    """Check every file of the checkpoint that will be ``read`` against its manifest before anything reads it;
    every process calls it and checks a share of the files. Raises ``CheckpointError`` naming each damaged file,
    then ``advice``."""
    folder = Path(folder)
    manifest = folder / MANIFEST_FILE
    try:
        files: dict[str, dict[str, Any]] = json.loads(manifest.read_text())["files"]
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {folder} has no {MANIFEST_FILE}: its save never finished, or an older "
                              f"glad-train wrote it; {advice.split(' (')[0]}") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"checkpoint {folder}: {MANIFEST_FILE} is damaged ({err})") from err
    names = sorted(name for name in files if read(name))[env.rank :: env.world_size]
    problems = [problem for name in names if (problem := _check_file(folder, name, files[name])) is not None]
    problems = sorted(gather_lists(problems, env))
    if problems:
        raise CheckpointError(f"checkpoint {folder} is damaged, refusing it: {'; '.join(problems)}; {advice}")


def check_init_from(folder: str | Path, env: DistEnv) -> None:
    """Refuse an ``--init-from`` folder that cannot start a run before a tensor of it is read: a glad-train
    checkpoint is checked against its manifest (a published UniVLA folder has none), and an intermediate one,
    which holds the training state but no exported student, is named for what it is."""
    folder = Path(folder)
    if not (folder / STATE_FILE).is_file():  # not glad-train's: a published UniVLA folder, read as it is
        return
    if not (folder / SINGLE_FILE).is_file() and not (folder / INDEX_FILE).is_file():
        exported = [p for p in sorted(folder.parent.glob("step_*")) if (p / SINGLE_FILE).is_file()
                    or (p / INDEX_FILE).is_file()]  # fmt: skip
        instead = f"start from {exported[-1]}, the run's newest checkpoint that holds one" if exported else (
            "start from the checkpoint at the end of an invocation, the only ones that hold one")
        raise CheckpointError(f"--init-from {folder} is an intermediate checkpoint: it holds the training state but "
                              f"no exported student ({SINGLE_FILE}); continue that run with --resume {folder}, or "
                              f"{instead}")
    # The student's files alone: the training state (a 7B's ~90 GB of optimizer shards) is not read.
    verify_checkpoint(folder, env, advice="start from another checkpoint (--init-from DIR)",
                      read=lambda name: not name.startswith(f"{TRAIN_DIR}/") and name != STATE_FILE)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The training state of checkpoint ``path`` but its tensors (those: ``load_training_state``)."""
    file = Path(path) / STATE_FILE
    try:
        # Our own files: they hold RNG states (numpy arrays, tuples), which the weights-only loader refuses.
        payload = torch.load(file, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several kinds for a truncated or foreign file
        raise CheckpointError(f"cannot read checkpoint {file}: {err}") from err
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{file} has checkpoint format {payload.get('format')}; expected {CHECKPOINT_FORMAT}")
    return payload


def load_training_state(path: str | Path, model: nn.Module, optimizer: torch.optim.Optimizer) -> None:
    """Load the model's and AdamW's tensors of checkpoint ``path`` into ``model`` and ``optimizer``, resharded to
    however they are spread now; every process calls it."""
    # get_state_dict also gives a fresh optimizer its state tensors (a zero-learning-rate step), to load into.
    model_state, optimizer_state = get_state_dict(model, optimizer)
    tensors = {"model": model_state, "optimizer": optimizer_state}
    try:
        with _single_process_quiet():
            dcp.load(tensors, checkpoint_id=Path(path) / TRAIN_DIR, no_dist=not dist.is_initialized())
    except (Exception, CheckpointException) as err:  # DCP's is a BaseException, which `except Exception` misses
        raise CheckpointError(f"cannot load the training state of {path}: {_failure_text(err)}") from err
    set_state_dict(model, optimizer, model_state_dict=tensors["model"], optim_state_dict=tensors["optimizer"])


def check_resumable(saved: dict[str, Any], config: RunConfig, world_size: int, tokenizer: str,
                    split: dict[str, Any], inputs: dict[str, dict[str, Any] | None] | None = None,
                    action_mode: str | None = None) -> None:
    """Refuse to resume a checkpoint written with settings that change what is computed.

    ``saved``: the checkpoint's ``load_checkpoint``; ``tokenizer``: this run's tokenizer fingerprint; ``split``:
    this run's episodes and frames; ``inputs``: the identity of each store array the run reads (``None`` for one it
    does not read), by array name.
    """
    was, wanted = backfilled(type(config), saved["config"]), config.to_dict()
    may_change = resume_fields(type(config), "safe") | resume_fields(type(config), "checked")
    differences = [f"{k}: checkpoint {was.get(k)!r}, now {wanted[k]!r}" for k in wanted
                   if k not in may_change and was.get(k) != wanted[k]]
    batch_then, batch_now = was["batch_size"] * saved["world_size"], config.batch_size * world_size
    if batch_then != batch_now:
        differences.append(f"samples per micro-batch (processes x --batch-size): checkpoint {saved['world_size']} x "
                           f"{was['batch_size']} = {batch_then}, now {world_size} x {config.batch_size} = {batch_now}")
    if saved["tokenizer"] != tokenizer:
        differences.append(f"tokenizer: {config.tokenizer or 'the built-in one'} is not the one the checkpoint was "
                           f"trained with ({was.get('tokenizer') or 'the built-in one'}): its vocabulary differs")
    if action_mode is not None and saved.get("action_mode", action_mode) != action_mode:
        differences.append(f"actions: the checkpoint trained on {saved['action_mode']}, this run would train on "
                           f"{action_mode} (give --actions {saved['action_mode']})")
    if saved["split"] != split:
        differences.append(f"episodes: checkpoint {saved['split']}, now {split}")
    # Checkpoints before the inputs were recorded as a whole recorded the latent actions' alone.
    saved_inputs = saved.get("inputs") or {"latent_actions": saved.get("latent_actions")}
    for name, now in (inputs or {}).items():
        if name not in saved_inputs or saved_inputs[name] == now:
            continue
        was_identity, now_identity = saved_inputs[name] or {}, now or {}
        changed = sorted(k for k in set(was_identity) | set(now_identity) if was_identity.get(k) != now_identity.get(k))
        differences.append(f"{name.replace('_', ' ')}: the store's were made otherwise since the checkpoint "
                           f"({', '.join(changed)}); a resumed run trains on what its checkpoint trained on")
    if differences:
        raise CheckpointError("cannot resume with other settings than the checkpoint's: " + "; ".join(differences))
