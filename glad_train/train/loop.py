"""GLaD pretraining from cached targets: setup → (load checkpoint) → train → save → cleanup.

The teacher never runs: targets come from the feature store, and nothing here imports featcache's teacher code.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from featcache.store import FeatureStore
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
    StoreCodes,
    StudentView,
    TargetReader,
    UniVLAAugment,
    action_bounds,
    check_rows_written,
    crop_targets,
    frames_of,
    load_tokenizer,
    make_loader,
    open_latent_actions,
    open_paired,
    split_episodes,
    teacher_crop,
)
from glad_train.errors import ConfigError, DataMismatchError
from glad_train.model import PATCH_GRID, GladModel, make_student, rebuild_buffers
from glad_train.train.checkpoint import (
    check_resumable,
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

__all__ = ["PretrainResult", "PretrainRecipe", "pretrain"]

log = logging.getLogger("glad_train")

_BATCH_KEYS = ("pixels", "input_ids", "attention_mask", "labels", "targets")
METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "loss_curve.png"
CHECKPOINTS_DIR = "checkpoints"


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
    rank: int = 0  # of the process that returns it: under torchrun, every process returns one

    @property
    def final(self) -> dict[str, Any]:
        return self.history[-1] if self.history else {}


class PretrainRecipe:
    def __init__(self, config: PretrainConfig) -> None:
        self.config = config
        self.state = TrainState()
        self.result = PretrainResult(out=config.out, steps=0)
        self.checkpoint_path: Path | None = None  # the checkpoint this run resumes from
        self.metrics: MetricsLog | None = None

    # ── setup ──────────────────────────────────────────────────────────────────────────────────────────────────
    def setup(self) -> None:
        cfg = self.config
        self.env: DistEnv = init_distributed(cfg.device, group=cfg.strategy != "ddp")
        self.result.rank = self.env.rank
        self._claim_out()
        if cfg.report_to == "tensorboard":
            tensorboard_writer()  # on every rank, so that all stop here, not rank 0 alone at its first record
        torch.manual_seed(cfg.seed)
        checkpoint = self._load_checkpoint()
        self._setup_data(checkpoint)
        self._setup_model()
        self._setup_optimizer(checkpoint)
        if checkpoint is not None:
            self.state = TrainState(**checkpoint["state"])
            restore_rng(checkpoint["rng"])
        self.train_module = self.parallel.wrap(self.model)
        if self.env.is_main:
            self.metrics = MetricsLog(Path(cfg.out) / METRICS_FILE, self.state.step if checkpoint else None,
                                      tensorboard=cfg.report_to == "tensorboard")

    def _claim_out(self) -> None:
        """Refuse a used ``--out`` unless resuming or ``--overwrite``: a new run there would truncate the old
        metrics and leave its checkpoints for ``--resume`` to pick up."""
        cfg, out = self.config, Path(self.config.out)
        held = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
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
        verify_checkpoint(self.checkpoint_path, self.env)
        return load_checkpoint(self.checkpoint_path)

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
        self.actions, codes = self._actions(checkpoint)
        # What made the cached codes: a resume refuses codes rebuilt since by another model or window.
        self.codes_identity = None if codes is None else {
            name: value for name, value in codes.provenance.identity().items() if name.startswith("teacher.")
        }
        if codes is not None:
            left_out = {q.episode for q in codes.quarantine if q.camera == paired.camera}
            self.paired = paired = replace(paired, quarantined=paired.quarantined | left_out)
        view = StudentView(teacher_crop(*paired.frame_shape, paired.preprocessing))
        spec = PairedSpec(paired.root, paired.cache, paired.camera, view, cfg.verify_checksums)
        train_eps, val_eps = map(paired.usable, split_episodes(len(paired.info.episodes), cfg.val_episodes))
        if paired.quarantined:
            log.warning("leaving out quarantined episodes %s (no targets or latent actions for %s)",
                        sorted(paired.quarantined), paired.camera)
        train_frames, val_frames = frames_of(paired.info, train_eps), frames_of(paired.info, val_eps)
        for store in [s for s in (paired.store, codes) if s is not None]:
            check_rows_written(paired, train_frames, store)
            check_rows_written(paired, val_frames, store)
        collate = Collate(self.tokenizer.pad_id)
        pin = self.env.device.type == "cuda"
        augment = UniVLAAugment(cfg.seed) if cfg.image_aug == "univla" else None
        self.sampler = EpochBatchSampler(len(train_frames), cfg.batch_size, cfg.seed, self.env.rank,
                                         self.env.world_size, with_epoch=augment is not None)
        self.train_data = GladDataset(spec, train_frames, self.tokenizer, self.actions, with_targets=False,
                                      augment=augment)
        self.read_targets = TargetReader(paired.cache, paired.camera, cfg.verify_checksums, pin)
        self.loader = make_loader(self.train_data, self.sampler, collate, cfg.num_workers, pin)
        self.val_loader = None
        if len(val_frames):
            val_sampler = EpochBatchSampler(len(val_frames), cfg.batch_size, cfg.seed, self.env.rank,
                                            self.env.world_size, shuffle=False, drop_last=False)
            val_data = GladDataset(spec, val_frames, self.tokenizer, self.actions, with_targets=False,
                                   eval_crop=cfg.eval_crop)
            self.val_loader = make_loader(val_data, val_sampler, collate, 0, pin)
        self.split = {"train_episodes": train_eps, "val_episodes": val_eps,
                      "train_frames": len(train_frames), "val_frames": len(val_frames)}
        if checkpoint is not None:
            check_resumable(checkpoint, cfg, self.env.world_size, self.tokenizer.fingerprint, self.split,
                            self.codes_identity)

    def _actions(self, checkpoint: dict[str, Any] | None) -> tuple[ActionTokens, FeatureStore | None]:
        """The action tokens, and the store's latent actions where the codes come from there."""
        cfg = self.config
        if cfg.action_mode == "latent":
            if cfg.action_column is not None:
                return LatentActions(ColumnCodes(cfg.action_column), self.tokenizer.act_ids), None
            codes = open_latent_actions(self.paired, cfg.verify_checksums)
            teacher = codes.provenance.teacher
            log.info("latent actions from store %s: %s, window %d%s", cfg.cache, teacher.name, teacher.params["window"],
                     "" if teacher.real_teacher else " (random weights: not a real latent action model)")
            source = StoreCodes(self.paired.cache, self.paired.camera, cfg.verify_checksums)
            return LatentActions(source, self.tokenizer.act_ids), codes
        column = cfg.action_column or "action"
        # A resumed run keeps its bins even if the dataset's statistics moved since (the dataset grew).
        low, high = checkpoint["action_bounds"] if checkpoint is not None else action_bounds(self.paired.root, column)
        return BinnedActions(column, self.tokenizer.bins_start, tuple(low), tuple(high)), None

    def _setup_model(self) -> None:
        cfg = self.config
        # A resumed run's tensors are in its checkpoint's sharded training state: only the layout is built here (on
        # the meta device, from the checkpoint's config.json), sharded, then filled by load_training_state.
        resuming = self.checkpoint_path is not None
        student = make_student(cfg.preset, self.checkpoint_path or cfg.init_from, self.tokenizer.size,
                               self.tokenizer.pad_id, layout_only=resuming)
        if cfg.freeze_vision:
            student.vision_backbone.requires_grad_(False)
        with torch.device("meta") if resuming else contextlib.nullcontext():
            self.model = GladModel(student, self.paired.feature_dim, cfg.align_layer, cfg.distill_weight,
                                   cfg.distill_loss)
        use_bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and self.env.device.type == "cuda")
        self.parallel = Parallel.create(cfg.strategy, self.env, cfg.shard_size)
        self.parallel.prepare(self.model, bf16=use_bf16, activation_checkpointing=cfg.activation_checkpointing)
        if resuming:
            self.model.to_empty(device=self.env.device)
            rebuild_buffers(self.model.student, self.env.device)
        elif not self.parallel.sharded:  # fully_shard has moved its units to the mesh's device
            self.model.to(self.env.device)
        # bf16 is autocast's on top of FSDP's bf16 parameters too, as OpenVLA trains: it keeps softmax and the
        # losses in fp32.
        self.autocast = (lambda: torch.autocast(self.env.device.type, dtype=torch.bfloat16)) if use_bf16 \
            else contextlib.nullcontext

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
        if checkpoint is not None:
            assert self.checkpoint_path is not None  # _load_checkpoint sets both
            load_training_state(self.checkpoint_path, self.model, self.optimizer)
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
        moved = {k: batch[k].to(self.env.device, non_blocking=True) for k in _BATCH_KEYS}
        if "boxes" in batch:  # an augmented or centre-cropped image: its target resampled to the region it shows
            moved["targets"] = crop_targets(moved["targets"], self.paired.grid, batch["boxes"])
        return moved

    def train(self) -> PretrainResult:
        cfg, env = self.config, self.env
        module = self.train_module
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
                with self.parallel.micro_batch(module, last=micro == cfg.grad_accum - 1):
                    with self.autocast():
                        out = module(**batch)
                    (out.loss / cfg.grad_accum).backward()
                for key in sums:
                    sums[key] += float(getattr(out, key).detach()) / cfg.grad_accum
            grad_norm = self.parallel.clip_grad_norm(self.trainable, cfg.optim.clip_grad)
            self.optimizer.step()
            self.scheduler.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.state.step += 1
            self.state.samples += samples_per_step
            bar.update(1)

            if self.state.step % cfg.log_every == 0 or self.state.step == last:
                now = time.perf_counter()
                record = {"step": self.state.step, "split": "train", **mean_across(sums, env),
                          "lr": self.scheduler.get_last_lr()[0], "grad_norm": grad_norm,
                          "samples_per_s": samples_per_step * cfg.log_every / max(now - timer, 1e-9),
                          "epoch": self.state.epoch, "samples": self.state.samples}
                timer = now
                self.result.history.append(record)
                if self.metrics:
                    self.metrics.write(record)
                bar.set_postfix(loss=f"{record['loss']:.4f}", distill=f"{record['distill']:.4f}")
                if env.is_main and not show and (self.state.step % print_every == 0 or self.state.step == last):
                    log.info("step %d/%d  loss %.4f  action_ce %.4f  distill %.4f  %.1f samples/s", self.state.step,
                             cfg.steps, record["loss"], record["action_ce"], record["distill"],
                             record["samples_per_s"])
            if cfg.eval_every and self.state.step % cfg.eval_every == 0 and self.state.step < last:
                self.evaluate()
            if cfg.checkpoint_every and self.state.step % cfg.checkpoint_every == 0 and self.state.step < last:
                self.save()
        bar.close()
        elapsed = time.perf_counter() - started
        self.result.samples_per_s = (self.state.step - first_step) * samples_per_step / max(elapsed, 1e-9)
        if self.val_loader is not None:
            self.evaluate()
        self.save(export=True)
        self.result.steps = self.state.step
        return self.result

    @torch.no_grad()
    def evaluate(self) -> dict[str, Any]:
        """Mean losses over the validation episodes (all ranks' shares together)."""
        assert self.val_loader is not None
        self.model.eval()
        sums = {"loss": 0.0, "action_ce": 0.0, "distill": 0.0, "action_accuracy": 0.0}
        count = forwards = 0
        for batch in self.val_loader:
            out = self._validation_forward(batch)
            n = batch["pixels"].shape[0]
            for key in sums:
                sums[key] += float(getattr(out, key)) * n
            count, forwards = count + n, forwards + 1
        if self.parallel.sharded:
            # A sharded forward is collective (each unit's parameters are gathered from every rank): a rank whose
            # share ran out first (the validation split is not padded to the world size) runs, uncounted, as many
            # forwards as the rank with the most batches.
            for _ in range(len(self.val_loader.batch_sampler) - forwards):
                self._validation_forward(self.val_loader.collate_fn([self.val_loader.dataset[0]]))
        totals = mean_across(sums | {"count": float(count)}, self.env)
        record = {"step": self.state.step, "split": "val",
                  **{k: totals[k] / max(totals["count"], 1e-9) for k in sums}}
        self.result.validation.append(record)
        if self.metrics:
            self.metrics.write(record)
        self.model.train()
        return record

    def _validation_forward(self, batch: dict[str, torch.Tensor]) -> Any:
        with self.autocast():
            return self.model(**self._on_device(batch))

    # ── save / cleanup ─────────────────────────────────────────────────────────────────────────────────────────
    def save(self, export: bool = False) -> Path:
        """A checkpoint to continue exactly from (every rank writes its shards); with ``export``, the student also
        in UniVLA's layout, for UniVLA's code and ``--init-from``."""
        bounds = (self.actions.low, self.actions.high) if isinstance(self.actions, BinnedActions) else None
        path = save_checkpoint(self.config.out, self.state.step, self.model, self.optimizer, {
            "config": self.config.to_dict(),
            "world_size": self.env.world_size,
            "tokenizer": self.tokenizer.fingerprint,
            "action_bounds": bounds,
            "split": self.split,
            "latent_actions": self.codes_identity,
            "scheduler": self.scheduler.state_dict(),
            "state": self.state.to_dict(),
            "rng": capture_rng(),
        }, self.env, export=export, keep=self.config.keep_checkpoints)
        self.result.checkpoint = str(path)
        return path

    def cleanup(self) -> None:
        if self.metrics is not None:
            self.metrics.close()
        env = getattr(self, "env", None)
        if env is not None and env.is_main and self.result.history:
            metrics_path = Path(self.config.out) / METRICS_FILE
            self.result.metrics_path = str(metrics_path)
            if self.config.plot:
                curve = plot_loss_curve(read_metrics(metrics_path), Path(self.config.out) / CURVE_FILE)
                self.result.curve_path = None if curve is None else str(curve)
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
