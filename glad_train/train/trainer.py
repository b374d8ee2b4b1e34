"""The training skeleton every recipe shares: setup → (load checkpoint) → train → save → cleanup.

A recipe (``glad_train.train.recipes``) is a ``Recipe`` record of what the skeleton asks of it, each a function of
the run that returns its parts: its data (``build_data`` → ``DataParts``: the samplers and loaders, how a batch goes
onto the device, what its checkpoints carry), its model (``build_model`` → ``ModelParts``: an objective whose
forward returns named terms, ``.loss`` the one minimised, placed on the processes) and what its exports write
(``exporter``). Nothing of a recipe is a subclass: the skeleton does the rest the same way for all of them:
micro-batches and gradient accumulation, clipping, the guard against non-finite numbers, logging, evaluation,
checkpoints and resume.
"""

from __future__ import annotations

import contextlib
import logging
import math
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from glad_train.config import RunConfig
from glad_train.errors import ConfigError, TrainingDivergedError
from glad_train.train.checkpoint import (
    Exporter,
    load_checkpoint,
    load_training_state,
    resolve_resume,
    save_checkpoint,
    verify_checkpoint,
)
from glad_train.train.distributed import DistEnv, barrier, close_distributed, init_distributed, mean_across
from glad_train.train.metrics import TENSORBOARD_DIR, MetricsLog, plot_loss_curve, read_metrics, tensorboard_writer
from glad_train.train.parallel import Parallel
from glad_train.train.schedule import LRSchedule
from glad_train.train.state import TrainState, capture_rng, restore_rng

__all__ = ["CHECKPOINTS_DIR", "CURVE_FILE", "METRICS_FILE", "DataParts", "ModelParts", "Recipe", "RunResult",
           "Trainer"]

log = logging.getLogger("glad_train")

METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "loss_curve.png"
CHECKPOINTS_DIR = "checkpoints"

Batch = dict[str, torch.Tensor]


@dataclass
class RunResult:
    out: str
    steps: int
    history: list[dict[str, Any]] = field(default_factory=list)  # this invocation's train records
    validation: list[dict[str, Any]] = field(default_factory=list)
    checkpoint: str | None = None
    resumed_from: str | None = None
    metrics_path: str | None = None
    curve_path: str | None = None
    samples_per_s: float = 0.0
    trains_on: dict[str, Any] = field(default_factory=dict)  # the camera, split, actions and targets of the run
    rank: int = 0  # of the process that returns it: under torchrun, every process returns one

    @property
    def final(self) -> dict[str, Any]:
        return self.history[-1] if self.history else {}

    def to_dict(self) -> dict[str, Any]:
        """What the command line prints: the final metrics of training and validation, and the files written."""
        return {"steps": self.steps, "train": self.final, "validation": self.validation[-1] if self.validation else {},
                "samples_per_s": self.samples_per_s, "checkpoint": self.checkpoint, "resumed_from": self.resumed_from,
                "metrics": self.metrics_path, "loss_curve": self.curve_path,
                "trains_on": self.trains_on}  # fmt: skip


@dataclass(kw_only=True)
class DataParts:
    """What a recipe's data setup returns; all the skeleton reads of its data. A recipe's own data parts extend it
    with what its model and exporter read."""

    sampler: Any  # an EpochBatchSampler: set_position(epoch, batch) before each pass over ``loader``
    loader: torch.utils.data.DataLoader
    val_loader: torch.utils.data.DataLoader | None
    on_device: Callable[[Batch], Batch]  # a loader's batch as the objective's keyword arguments, on the device
    batch_size_of: Callable[[Batch], int]  # the samples of a loader's batch
    checkpoint_contents: dict[str, Any]  # what a checkpoint carries besides the tensors and the skeleton's state
    trains_on: dict[str, Any] = field(default_factory=dict)  # what the run trains on, for its start line and result


@dataclass
class ModelParts:
    """What a recipe's model setup returns: the objective (the student as ``.student``), placed on the processes."""

    model: nn.Module
    parallel: Parallel
    autocast: Callable[[], contextlib.AbstractContextManager]


def _never(config: Any) -> int:
    return 0


@dataclass(frozen=True)
class Recipe:
    """A recipe, as the skeleton asks for it: functions of the run that return its parts."""

    title: str
    loss_terms: tuple[str, ...]  # the reported terms that are losses (plotted)
    build_data: Callable[[Any, DistEnv, dict[str, Any] | None], DataParts]  # (config, env, checkpoint or None)
    build_model: Callable[[Any, DistEnv, DataParts, Path | None], ModelParts]  # (…, checkpoint folder or None)
    # (config, data, model) → what an export writes into a checkpoint folder from the whole model state dict
    exporter: Callable[[Any, DataParts, nn.Module], Exporter]
    export_every: Callable[[Any], int] = _never  # steps between exports besides the last (0: only at the end)


class Trainer:
    """One run of ``recipe`` as ``config`` describes it."""

    def __init__(self, config: RunConfig, recipe: Recipe) -> None:
        self.config = config
        self.recipe = recipe
        self.state = TrainState()
        self.result = RunResult(out=config.out, steps=0)
        self.checkpoint_path: Path | None = None  # the checkpoint this run resumes from
        self.metrics: MetricsLog | None = None

    def on_device(self, batch: Batch) -> Batch:
        return self.data.on_device(batch)

    # ── setup ──────────────────────────────────────────────────────────────────────────────────────────────────
    def setup(self) -> None:
        cfg = self.config
        log.info("%s: starting (store %s, out %s)", self.recipe.title, cfg.cache, cfg.out)
        cfg.check_paths()
        self.env: DistEnv = init_distributed(cfg.device, group=cfg.strategy != "ddp")
        self.result.rank = self.env.rank
        self._claim_out()
        if cfg.report_to == "tensorboard":
            tensorboard_writer()  # on every rank, so that all stop here, not rank 0 alone at its first record
        torch.manual_seed(cfg.seed)
        checkpoint = self._load_checkpoint()
        self.data = self.recipe.build_data(cfg, self.env, checkpoint)
        self.result.trains_on = self.data.trains_on
        placed = self.recipe.build_model(cfg, self.env, self.data, self.checkpoint_path)
        self.model, self.parallel, self.autocast = placed.model, placed.parallel, placed.autocast
        self.exporter = self.recipe.exporter(cfg, self.data, self.model)
        self._setup_optimizer(checkpoint)
        if checkpoint is not None:
            self.state = TrainState(**checkpoint["state"])
            restore_rng(checkpoint["rng"])
            log.info("resuming from %s at step %d of %d", self.checkpoint_path, self.state.step, cfg.steps)
        self.train_module = self.parallel.wrap(self.model)

    def _claim_out(self) -> None:
        """Refuse a used ``--out`` unless resuming or ``--overwrite``: a new run there would truncate the old
        metrics and leave its checkpoints for ``--resume`` to pick up. A folder holding nothing but an empty
        metrics file (a run that failed to start) is not a used one."""
        cfg, out = self.config, Path(self.config.out)
        held = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
        if held == [METRICS_FILE] and (out / METRICS_FILE).stat().st_size == 0:
            held = []
        if held and cfg.resume is None and not cfg.overwrite:
            shown = ", ".join(held[:5]) + (" …" if len(held) > 5 else "")
            raise ConfigError(f"--out {out} is not empty ({shown}); give --resume to continue the run there, "
                              "--overwrite to start again, or another --out")
        barrier(self.env)  # every rank has looked before rank 0 writes or deletes anything
        if held and cfg.overwrite and self.env.is_main:
            for name in (CHECKPOINTS_DIR, TENSORBOARD_DIR):
                shutil.rmtree(out / name, ignore_errors=True)
            for name in (METRICS_FILE, CURVE_FILE):
                (out / name).unlink(missing_ok=True)

    def _load_checkpoint(self) -> dict[str, Any] | None:
        if self.config.resume is None:
            return None
        self.checkpoint_path = resolve_resume(self.config.resume, self.config.out)
        self.result.resumed_from = str(self.checkpoint_path)
        verify_checkpoint(self.checkpoint_path, self.env)
        return load_checkpoint(self.checkpoint_path)

    def _setup_optimizer(self, checkpoint: dict[str, Any] | None) -> None:
        optim = self.config.optim
        self.trainable = [p for p in self.model.parameters() if p.requires_grad]
        decay = [p for p in self.trainable if p.ndim >= 2]
        no_decay = [p for p in self.trainable if p.ndim < 2]
        self.optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": optim.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=optim.lr, betas=optim.betas, fused=self.env.device.type == "cuda",
        )
        schedule = LRSchedule(self.config.steps, optim.warmup_steps, optim.schedule, optim.min_lr_ratio)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, schedule)
        if checkpoint is not None and self.checkpoint_path is not None:  # _load_checkpoint sets both
            load_training_state(self.checkpoint_path, self.model, self.optimizer)
            # The position in the schedule is the checkpoint's, the schedule this run's (--steps may change):
            # LambdaLR would otherwise copy the old schedule's fields into this one.
            self.scheduler.load_state_dict(checkpoint["scheduler"] | {"lr_lambdas": [None]})
            for group, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs, strict=True):
                group["lr"] = base * schedule(self.scheduler.last_epoch)
            self.scheduler._last_lr = [group["lr"] for group in self.optimizer.param_groups]

    # ── train ──────────────────────────────────────────────────────────────────────────────────────────────────
    def _batches(self) -> Iterator[Batch]:
        """Micro-batches forever, epoch after epoch, starting where the state says the last run stopped."""
        while True:
            self.data.sampler.set_position(self.state.epoch, self.state.batch_in_epoch)
            for batch in self.data.loader:
                self.state.batch_in_epoch += 1
                yield self.on_device(batch)
            self.state.epoch, self.state.batch_in_epoch = self.state.epoch + 1, 0

    def train(self) -> RunResult:
        cfg, env = self.config, self.env
        last = cfg.steps if cfg.stop_after is None else min(cfg.steps, self.state.step + cfg.stop_after)
        self.result.steps = self.state.step
        if self.state.step >= last:
            # Nothing left: no evaluation, no export (the 7B would gather 30 GB onto rank 0 for nothing).
            log.info("nothing to do: the run is at step %d of %d", self.state.step, cfg.steps)
            self.result.checkpoint = str(self.checkpoint_path)  # the finished run's, which this rerun resumed
            return self.result
        if env.is_main:
            self.metrics = MetricsLog(Path(cfg.out) / METRICS_FILE, self.state.step if self.checkpoint_path else None,
                                      tensorboard=cfg.report_to == "tensorboard")  # fmt: skip
        module = self.train_module
        show = env.is_main and (cfg.progress if cfg.progress is not None else sys.stderr.isatty())
        bar = tqdm(total=last, initial=self.state.step, desc=self.recipe.title, disable=not show, dynamic_ncols=True)
        print_every = max(1, (last - self.state.step) // 10)
        batches = self._batches()
        samples_per_step = cfg.batch_size * cfg.grad_accum * env.world_size
        self.model.train()
        first_step, started, timer = self.state.step, time.perf_counter(), time.perf_counter()
        while self.state.step < last:
            # One optimizer step: grad_accum micro-batches, gradients synchronised on the last one only.
            sums: dict[str, float] = {}
            for micro in range(cfg.grad_accum):
                batch = next(batches)
                with self.parallel.micro_batch(module, last=micro == cfg.grad_accum - 1):
                    with self.autocast():
                        out = module(**batch)
                    (out.loss / cfg.grad_accum).backward()
                for name, value in out.terms().items():
                    sums[name] = sums.get(name, 0.0) + float(value.detach()) / cfg.grad_accum
            grad_norm = self.parallel.clip_grad_norm(self.trainable, cfg.optim.clip_grad)
            terms = mean_across(sums, env)  # every rank sees the same numbers, so all stop together if they must
            self._refuse_non_finite(terms | {"grad_norm": grad_norm})
            self.optimizer.step()
            self.scheduler.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.state.step += 1
            self.state.samples += samples_per_step
            bar.update(1)

            if self.state.step % cfg.log_every == 0 or self.state.step == last:
                now = time.perf_counter()
                record = {"step": self.state.step, "split": "train", **terms,
                          "lr": self.scheduler.get_last_lr()[0], "grad_norm": grad_norm,
                          "samples_per_s": samples_per_step * cfg.log_every / max(now - timer, 1e-9),
                          "epoch": self.state.epoch, "samples": self.state.samples}  # fmt: skip
                timer = now
                self.result.history.append(record)
                if self.metrics:
                    self.metrics.write(record)
                bar.set_postfix({name: f"{terms[name]:.4f}" for name in self.recipe.loss_terms if name in terms})
                if env.is_main and not show and (self.state.step % print_every == 0 or self.state.step == last):
                    log.info("step %d/%d  %s  %.1f samples/s", self.state.step, cfg.steps, _terms_text(terms),
                             record["samples_per_s"])
            if cfg.eval_every and self.state.step % cfg.eval_every == 0 and self.state.step < last:
                self.evaluate()
            export_every = self.recipe.export_every(cfg)
            export = bool(export_every) and self.state.step % export_every == 0
            checkpoint = bool(cfg.checkpoint_every) and self.state.step % cfg.checkpoint_every == 0
            if (checkpoint or export) and self.state.step < last:
                self.save(export=export)
        bar.close()
        elapsed = time.perf_counter() - started
        self.result.samples_per_s = (self.state.step - first_step) * samples_per_step / max(elapsed, 1e-9)
        if self.data.val_loader is not None:
            self.evaluate()
        self.save(export=True)
        self.result.steps = self.state.step
        if env.is_main:
            validation = self.result.validation[-1:] and f"; validation {_terms_text(self.result.validation[-1])}"
            log.info("step %d: %s, %.1f samples/s%s; checkpoint %s", self.state.step, _terms_text(self.result.final),
                     self.result.samples_per_s, validation or "", self.result.checkpoint)
        return self.result

    def _refuse_non_finite(self, values: dict[str, float]) -> None:
        """Stop before the optimizer step (and so before any checkpoint) of a step whose loss, any term or whose
        gradient norm is not finite: its update would spoil every weight."""
        bad = {name: value for name, value in values.items() if not math.isfinite(value)}
        if bad:
            saved = sorted((Path(self.config.out) / CHECKPOINTS_DIR).glob("step_*"))
            raise TrainingDivergedError(
                f"step {self.state.step + 1}: {', '.join(f'{k} is {v}' for k, v in bad.items())}; stopped before "
                f"its optimizer step, nothing of it saved (newest checkpoint: {saved[-1] if saved else 'none'})"
            )

    @torch.no_grad()
    def evaluate(self) -> dict[str, Any]:
        """Mean terms over the validation split (all ranks' shares together)."""
        val_loader = self.data.val_loader
        if val_loader is None:
            raise ConfigError("--eval-every: this run has no validation split to evaluate on (see --val-episodes)")
        self.model.eval()
        sums: dict[str, float] = {}
        count = forwards = 0
        for batch in val_loader:
            out = self._validation_forward(batch)
            n = self.data.batch_size_of(batch)
            for name, value in out.terms().items():
                sums[name] = sums.get(name, 0.0) + float(value) * n
            count, forwards = count + n, forwards + 1
        if self.parallel.sharded:
            # A sharded forward is collective (each unit's parameters are gathered from every rank): a rank whose
            # share ran out first (the validation split is not padded to the world size) runs, uncounted, as many
            # forwards as the rank with the most batches.
            for _ in range(len(val_loader.batch_sampler) - forwards):
                self._validation_forward(val_loader.collate_fn([val_loader.dataset[0]]))
        totals = mean_across(sums | {"count": float(count)}, self.env)
        record = {"step": self.state.step, "split": "val",
                  **{k: totals[k] / max(totals["count"], 1e-9) for k in sums}}  # fmt: skip
        self.result.validation.append(record)
        if self.metrics:
            self.metrics.write(record)
        self.model.train()
        return record

    def _validation_forward(self, batch: Batch) -> Any:
        with self.autocast():
            return self.model(**self.on_device(batch))

    # ── save / cleanup ─────────────────────────────────────────────────────────────────────────────────────────
    def save(self, export: bool = False) -> Path:
        """A checkpoint to continue exactly from (every rank writes its shards); with ``export``, also what the
        recipe's exporter writes (the student in UniVLA's layout, for UniVLA's code and ``--init-from``)."""
        contents = self.data.checkpoint_contents | {
            "config": self.config.to_dict(),
            "world_size": self.env.world_size,
            "scheduler": self.scheduler.state_dict(),
            "state": self.state.to_dict(),
            "rng": capture_rng(),
        }
        path = save_checkpoint(self.config.out, self.state.step, self.model, self.optimizer, contents, self.env,
                               self.exporter if export else None, keep=self.config.keep_checkpoints)  # fmt: skip
        self.result.checkpoint = str(path)
        return path

    def cleanup(self) -> None:
        if self.metrics is not None:
            self.metrics.close()
        env = getattr(self, "env", None)
        metrics_path = Path(self.config.out) / METRICS_FILE
        if env is not None and env.is_main and (self.result.history or metrics_path.is_file()):
            self.result.metrics_path = str(metrics_path)
            if self.config.plot and self.result.history:
                curve = plot_loss_curve(read_metrics(metrics_path), Path(self.config.out) / CURVE_FILE,
                                        self.recipe.loss_terms, title=self.recipe.title)  # fmt: skip
                self.result.curve_path = None if curve is None else str(curve)
        if env is not None:
            close_distributed(env)

    def run(self) -> RunResult:
        try:
            self.setup()
            self.train()
        finally:
            self.cleanup()
        return self.result


def _terms_text(record: dict[str, Any]) -> str:
    return "  ".join(f"{name} {value:.4f}" for name, value in record.items()
                     if isinstance(value, float) and name not in ("lr", "samples_per_s"))
