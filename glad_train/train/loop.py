"""GLaD pretraining from cached targets: setup → (load checkpoint) → train → save → cleanup.

The teacher never runs: targets come from the feature store, and nothing here imports featcache's teacher code.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from glad_train.config import PretrainConfig
from glad_train.data import (
    ActionTokens,
    BinnedActions,
    Collate,
    ColumnCodes,
    EpochBatchSampler,
    GladDataset,
    LatentActions,
    PairedSpec,
    StudentView,
    TargetReader,
    action_bounds,
    check_rows_written,
    frames_of,
    load_tokenizer,
    make_loader,
    open_paired,
    split_episodes,
    teacher_crop,
)
from glad_train.errors import DataMismatchError
from glad_train.model import PATCH_GRID, GladModel, make_student
from glad_train.train.checkpoint import (
    check_resumable,
    load_alignment,
    load_checkpoint,
    resolve_resume,
    save_checkpoint,
)
from glad_train.train.distributed import DistEnv, close_distributed, init_distributed, mean_across
from glad_train.train.metrics import MetricsLog, plot_loss_curve, read_metrics
from glad_train.train.schedule import LRSchedule
from glad_train.train.state import TrainState, capture_rng, restore_rng

__all__ = ["PretrainResult", "PretrainRecipe", "pretrain"]

log = logging.getLogger("glad_train")

_BATCH_KEYS = ("pixels", "input_ids", "attention_mask", "labels", "targets")


@dataclass
class PretrainResult:
    out: str
    steps: int
    history: list[dict[str, Any]] = field(default_factory=list)  # this invocation's train records
    validation: list[dict[str, Any]] = field(default_factory=list)
    checkpoint: str | None = None
    metrics_path: str | None = None
    curve_path: str | None = None
    samples_per_s: float = 0.0

    @property
    def final(self) -> dict[str, Any]:
        return self.history[-1] if self.history else {}


class PretrainRecipe:
    def __init__(self, config: PretrainConfig) -> None:
        self.config = config
        self.state = TrainState()
        self.result = PretrainResult(out=config.out, steps=0)
        self.checkpoint_path: Path | None = None  # the checkpoint this run resumes from

    # ── setup ──────────────────────────────────────────────────────────────────────────────────────────────────
    def setup(self) -> None:
        self.env: DistEnv = init_distributed(self.config.device)
        torch.manual_seed(self.config.seed)
        checkpoint = self._load_checkpoint()
        self._setup_data(checkpoint)
        self._setup_model(checkpoint)
        self._setup_optimizer(checkpoint)
        if checkpoint is not None:
            self.state = TrainState(**checkpoint["state"])
            restore_rng(checkpoint["rng"])
        self.metrics = MetricsLog(Path(self.config.out) / "metrics.jsonl",
                                  resume_step=self.state.step if checkpoint else None) if self.env.is_main else None

    def _load_checkpoint(self) -> dict[str, Any] | None:
        if self.config.resume is None:
            return None
        self.checkpoint_path = resolve_resume(self.config.resume, self.config.out)
        checkpoint = load_checkpoint(self.checkpoint_path)
        check_resumable(checkpoint["config"], self.config)
        return checkpoint

    def _setup_data(self, checkpoint: dict[str, Any] | None) -> None:
        cfg = self.config
        self.paired = paired = open_paired(cfg.cache, cfg.root, cfg.camera, cfg.verify_checksums)
        if paired.grid != PATCH_GRID:
            rows, cols = PATCH_GRID
            raise DataMismatchError(
                f"store {cfg.cache} holds a {paired.grid[0]}x{paired.grid[1]} teacher grid ({paired.num_patches} "
                f"patches); the UniVLA student sees {rows}x{cols} patches ({rows * cols} image tokens): extract with "
                f"--grid {rows}x{cols}"
            )
        self.tokenizer = load_tokenizer(cfg.tokenizer)
        self.actions = self._actions(checkpoint)
        view = StudentView(teacher_crop(*paired.frame_shape, paired.preprocessing))
        spec = PairedSpec(paired.root, paired.cache, paired.camera, view, cfg.verify_checksums)
        train_eps, val_eps = map(paired.usable, split_episodes(len(paired.info.episodes), cfg.val_episodes))
        if paired.quarantined:
            log.warning("leaving out quarantined episodes %s (no targets for %s)", sorted(paired.quarantined),
                        paired.camera)
        train_frames, val_frames = frames_of(paired.info, train_eps), frames_of(paired.info, val_eps)
        check_rows_written(paired, train_frames)
        check_rows_written(paired, val_frames)
        collate = Collate(self.tokenizer.pad_id)
        pin = self.env.device.type == "cuda"
        self.sampler = EpochBatchSampler(len(train_frames), cfg.batch_size, cfg.seed, self.env.rank,
                                         self.env.world_size)
        self.train_data = GladDataset(spec, train_frames, self.tokenizer, self.actions, with_targets=False)
        self.read_targets = TargetReader(paired.cache, paired.camera, cfg.verify_checksums, pin)
        self.loader = make_loader(self.train_data, self.sampler, collate, cfg.num_workers, pin)
        self.val_loader = None
        if len(val_frames):
            val_sampler = EpochBatchSampler(len(val_frames), cfg.batch_size, cfg.seed, self.env.rank,
                                            self.env.world_size, shuffle=False, drop_last=False)
            self.val_loader = make_loader(GladDataset(spec, val_frames, self.tokenizer, self.actions,
                                                      with_targets=False), val_sampler, collate, 0, pin)
        self.split = {"train_episodes": train_eps, "val_episodes": val_eps,
                      "train_frames": len(train_frames), "val_frames": len(val_frames)}

    def _actions(self, checkpoint: dict[str, Any] | None) -> ActionTokens:
        cfg = self.config
        if cfg.action_mode == "latent":
            assert cfg.action_column is not None  # PretrainConfig refuses latent actions without a source
            return LatentActions(ColumnCodes(cfg.action_column), self.tokenizer.act_ids)
        column = cfg.action_column or "action"
        # A resumed run keeps its bins even if the dataset's statistics moved since (the dataset grew).
        low, high = checkpoint["action_bounds"] if checkpoint is not None else action_bounds(self.paired.root, column)
        return BinnedActions(column, self.tokenizer.bins_start, tuple(low), tuple(high))

    def _setup_model(self, checkpoint: dict[str, Any] | None) -> None:
        cfg = self.config
        # A resumed run's weights are its checkpoint's, which is a UniVLA checkpoint like any --init-from.
        start = self.checkpoint_path or cfg.init_from
        student = make_student(cfg.preset, start, self.tokenizer.size, self.tokenizer.pad_id)
        if cfg.freeze_vision:
            student.vision_backbone.requires_grad_(False)
        self.model = GladModel(student, self.paired.feature_dim, cfg.align_layer, cfg.distill_weight, cfg.distill_loss)
        if self.checkpoint_path is not None:
            self.model.align.load_state_dict(load_alignment(self.checkpoint_path))
        self.model.to(self.env.device)
        self.ddp = (DistributedDataParallel(self.model, device_ids=[self.env.device] if self.env.device.type == "cuda"
                                            else None) if self.env.distributed else None)
        use_bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and self.env.device.type == "cuda")
        self.autocast = (lambda: torch.autocast(self.env.device.type, dtype=torch.bfloat16)) if use_bf16 \
            else contextlib.nullcontext

    def _setup_optimizer(self, checkpoint: dict[str, Any] | None) -> None:
        optim = self.config.optim
        decay = [p for n, p in self.model.named_parameters() if p.requires_grad and p.ndim >= 2]
        no_decay = [p for n, p in self.model.named_parameters() if p.requires_grad and p.ndim < 2]
        self.optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": optim.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=optim.lr, betas=optim.betas, fused=self.env.device.type == "cuda",
        )
        schedule = LRSchedule(self.config.steps, optim.warmup_steps, optim.schedule, optim.min_lr_ratio)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, schedule)
        if checkpoint is not None:
            self.optimizer.load_state_dict(checkpoint["optimizer"])
            self.scheduler.load_state_dict(checkpoint["scheduler"])
            self.scheduler.lr_lambdas[0] = schedule  # the schedule follows this run's --steps

    # ── train ──────────────────────────────────────────────────────────────────────────────────────────────────
    def _batches(self) -> Iterator[dict[str, torch.Tensor]]:
        """Micro-batches forever, epoch after epoch, starting where the state says the last run stopped."""
        while True:
            self.sampler.set_position(self.state.epoch, self.state.batch_in_epoch)
            for batch in self.loader:
                self.state.batch_in_epoch += 1
                yield self._on_device(batch)
            self.state.epoch, self.state.batch_in_epoch = self.state.epoch + 1, 0

    def _on_device(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        batch = self.read_targets(batch)
        return {k: batch[k].to(self.env.device, non_blocking=True) for k in _BATCH_KEYS}

    def train(self) -> PretrainResult:
        cfg, env = self.config, self.env
        module = self.ddp or self.model
        last = cfg.steps if cfg.stop_after is None else min(cfg.steps, self.state.step + cfg.stop_after)
        show = env.is_main and (cfg.progress if cfg.progress is not None else sys.stderr.isatty())
        bar = tqdm(total=last, initial=self.state.step, desc="pretrain", disable=not show, dynamic_ncols=True)
        print_every = max(1, (last - self.state.step) // 10)
        batches = self._batches()
        samples_per_step = cfg.batch_size * cfg.grad_accum * env.world_size
        self.model.train()
        first_step, started, timer = self.state.step, time.perf_counter(), time.perf_counter()
        while self.state.step < last:
            # One optimizer step: grad_accum micro-batches, gradients synchronised on the last one only.
            sums = {"loss": 0.0, "action_ce": 0.0, "distill": 0.0, "action_accuracy": 0.0}
            for micro in range(cfg.grad_accum):
                batch = next(batches)
                sync = self.ddp is None or micro == cfg.grad_accum - 1
                with (contextlib.nullcontext() if sync else self.ddp.no_sync()), self.autocast():
                    out = module(**batch)
                (out.loss / cfg.grad_accum).backward()
                for key in sums:
                    sums[key] += float(getattr(out, key).detach()) / cfg.grad_accum
            grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.optim.clip_grad)
            self.optimizer.step()
            self.scheduler.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.state.step += 1
            self.state.samples += samples_per_step
            bar.update(1)

            if self.state.step % cfg.log_every == 0 or self.state.step == last:
                now = time.perf_counter()
                record = {"step": self.state.step, "split": "train", **mean_across(sums, env),
                          "lr": self.scheduler.get_last_lr()[0], "grad_norm": float(grad_norm),
                          "samples_per_s": samples_per_step * cfg.log_every / max(now - timer, 1e-9),
                          "epoch": self.state.epoch, "samples": self.state.samples}
                timer = now
                self.result.history.append(record)
                if self.metrics:
                    self.metrics.write(record)
                bar.set_postfix(loss=f"{record['loss']:.4f}", distill=f"{record['distill']:.4f}")
                if env.is_main and not show and (self.state.step % print_every == 0 or self.state.step == last):
                    print(f"step {self.state.step}/{cfg.steps}  loss {record['loss']:.4f}  action_ce "
                          f"{record['action_ce']:.4f}  distill {record['distill']:.4f}  "
                          f"{record['samples_per_s']:.1f} samples/s", file=sys.stderr, flush=True)
            if cfg.eval_every and self.state.step % cfg.eval_every == 0 and self.state.step < last:
                self.evaluate()
            if cfg.checkpoint_every and self.state.step % cfg.checkpoint_every == 0 and self.state.step < last:
                self.save()
        bar.close()
        elapsed = time.perf_counter() - started
        self.result.samples_per_s = (self.state.step - first_step) * samples_per_step / max(elapsed, 1e-9)
        if self.val_loader is not None:
            self.evaluate()
        self.save()
        self.result.steps = self.state.step
        return self.result

    @torch.no_grad()
    def evaluate(self) -> dict[str, Any]:
        """Mean losses over the validation episodes (all ranks' shares together)."""
        self.model.eval()
        sums = {"loss": 0.0, "action_ce": 0.0, "distill": 0.0, "action_accuracy": 0.0}
        count = 0
        for batch in self.val_loader:
            batch = self._on_device(batch)
            with self.autocast():
                out = self.model(**batch)
            n = batch["pixels"].shape[0]
            for key in sums:
                sums[key] += float(getattr(out, key)) * n
            count += n
        totals = mean_across(sums | {"count": float(count)}, self.env)
        record = {"step": self.state.step, "split": "val",
                  **{k: totals[k] / max(totals["count"], 1e-9) for k in sums}}
        self.result.validation.append(record)
        if self.metrics:
            self.metrics.write(record)
        self.model.train()
        return record

    # ── save / cleanup ─────────────────────────────────────────────────────────────────────────────────────────
    def save(self) -> Path | None:
        """A checkpoint to continue exactly from, and to load with UniVLA's code: the student in UniVLA's layout,
        the alignment MLP, and optimizer, scheduler, state, RNG and config beside them."""
        if not self.env.is_main:
            return None
        bounds = (self.actions.low, self.actions.high) if isinstance(self.actions, BinnedActions) else None
        path = save_checkpoint(self.config.out, self.state.step, self.model.student, self.model.align, {
            "config": self.config.to_dict(),
            "action_bounds": bounds,
            "split": self.split,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "state": self.state.to_dict(),
            "rng": capture_rng(),
        })
        self.result.checkpoint = str(path)
        return path

    def cleanup(self) -> None:
        env = getattr(self, "env", None)
        if env is not None and env.is_main and self.result.history:
            metrics_path = Path(self.config.out) / "metrics.jsonl"
            self.result.metrics_path = str(metrics_path)
            if self.config.plot:
                self.result.curve_path = str(plot_loss_curve(read_metrics(metrics_path),
                                                             Path(self.config.out) / "loss_curve.png"))
        if env is not None:
            close_distributed(env)


def pretrain(config: PretrainConfig) -> PretrainResult:
    """Run (or resume) GLaD pretraining as ``config`` describes; return the metrics of this invocation."""
    recipe = PretrainRecipe(config)
    try:
        recipe.setup()
        recipe.train()
    finally:
        recipe.cleanup()
    return recipe.result
