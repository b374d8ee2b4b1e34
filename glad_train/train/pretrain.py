"""GLaD pretraining from cached targets: the UniVLA student, the store's targets beside the dataset's frames, and
the GLaD objective, on the shared training skeleton (``glad_train.train.trainer``).

The teacher never runs: targets come from the feature store, and nothing here imports featcache's teacher code.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from featcache.arrays import LATENT_ACTIONS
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
from glad_train.model import PATCH_GRID, GladModel, GladOutput, UniVLA, make_student, rebuild_buffers
from glad_train.train.checkpoint import check_resumable
from glad_train.train.parallel import Parallel
from glad_train.train.trainer import RunResult, Trainer

__all__ = ["PretrainRecipe", "PretrainResult", "pretrain"]

log = logging.getLogger("glad_train")
EARLY_FUSION_FILE = "early_fusion.pt"

PretrainResult = RunResult


class PretrainRecipe(Trainer):
    title = "pretrain"
    loss_terms = GladOutput.loss_terms()

    def setup_data(self, checkpoint: dict[str, Any] | None) -> None:
        cfg = self.config
        self.paired = paired = open_paired(cfg.cache, cfg.root, cfg.camera, cfg.verify_checksums, cfg.target_array)
        teacher = paired.store.provenance.teacher
        log.info("targets: the %s array of store %s (teacher %s, layer %s, grid %s)", cfg.target_array, cfg.cache,
                 teacher.name, teacher.params.get("layer"), teacher.params.get("grid"))  # fmt: skip
        if paired.grid != PATCH_GRID:
            rows, cols = PATCH_GRID
            raise DataMismatchError(
                f"store {cfg.cache} holds a {paired.grid[0]}x{paired.grid[1]} teacher grid ({paired.num_patches} "
                f"patches); the UniVLA student sees {rows}x{cols} patches ({rows * cols} image tokens): extract with "
                f"--grid {rows}x{cols}"
            )
        self.tokenizer = load_tokenizer(cfg.tokenizer)
        self.actions, codes = self._actions(checkpoint)
        # What made every array the run reads: a resume refuses targets or codes rebuilt since by another teacher.
        self.inputs = {cfg.target_array: _rows_identity(paired.store), LATENT_ACTIONS: codes and _rows_identity(codes)}
        if codes is not None:
            left_out = {q.episode for q in codes.quarantine if q.camera == paired.camera}
            self.paired = paired = replace(paired, quarantined=paired.quarantined | left_out)
        view = StudentView(teacher_crop(*paired.frame_shape, paired.preprocessing))
        spec = PairedSpec(paired.root, paired.cache, paired.camera, view, cfg.verify_checksums, cfg.target_array)
        train_eps, val_eps = map(paired.usable, split_episodes(len(paired.info.episodes), cfg.val_episodes))
        if paired.quarantined:
            log.warning("leaving out quarantined episodes %s (no targets or latent actions for %s)",
                        sorted(paired.quarantined), paired.camera)
        train_frames, val_frames = self.sample_frames(train_eps), self.sample_frames(val_eps)
        for store in [s for s in (paired.store, codes) if s is not None]:
            check_rows_written(paired, train_frames, store)
            check_rows_written(paired, val_frames, store)
        collate = Collate(self.tokenizer.pad_id)
        pin = self.env.device.type == "cuda"
        augment = UniVLAAugment(cfg.seed) if cfg.image_aug == "univla" else None
        self.sampler = EpochBatchSampler(len(train_frames), cfg.batch_size, cfg.seed, self.env.rank,
                                         self.env.world_size, with_epoch=augment is not None or self.drawn_per_epoch)
        extras = self.item_extras()
        self.train_data = GladDataset(spec, train_frames, self.tokenizer, self.actions, with_targets=False,
                                      augment=augment, **extras)
        self.read_targets = TargetReader(paired.cache, paired.camera, cfg.verify_checksums, pin, array=cfg.target_array)
        self.loader = make_loader(self.train_data, self.sampler, collate, cfg.num_workers, pin)
        self.val_loader = None
        if len(val_frames):
            val_sampler = EpochBatchSampler(len(val_frames), cfg.batch_size, cfg.seed, self.env.rank,
                                            self.env.world_size, shuffle=False, drop_last=False)
            val_data = GladDataset(spec, val_frames, self.tokenizer, self.actions, with_targets=False,
                                   eval_crop=cfg.eval_crop, **extras)
            self.val_loader = make_loader(val_data, val_sampler, collate, 0, pin)
        self.split = {"train_episodes": train_eps, "val_episodes": val_eps,
                      "train_frames": len(train_frames), "val_frames": len(val_frames)}
        if checkpoint is not None:
            check_resumable(checkpoint, cfg, self.env.world_size, self.tokenizer.fingerprint, self.split,
                            self.inputs, self.action_mode)

    def sample_frames(self, episodes: list[int]) -> np.ndarray:
        """The frames of ``episodes`` that are samples: every one."""
        return frames_of(self.paired.info, episodes)

    def item_extras(self) -> dict[str, Any]:
        """What else the recipe's items carry (``GladDataset``'s keyword arguments)."""
        return {}

    drawn_per_epoch = False  # whether items draw something anew each epoch besides the augmentation

    def _actions(self, checkpoint: dict[str, Any] | None) -> tuple[ActionTokens, FeatureStore | None]:
        """The action tokens, and the store's latent actions where the codes come from there."""
        cfg = self.config
        self.action_mode = cfg.action_mode(store_has_codes=LATENT_ACTIONS in self.paired.store.arrays)
        if self.action_mode == "latent":
            if cfg.action_column is not None:
                log.info("actions: latent, four codes per frame from dataset column %r", cfg.action_column)
                return LatentActions(ColumnCodes(cfg.action_column), self.tokenizer.act_ids), None
            codes = open_latent_actions(self.paired, cfg.verify_checksums)
            teacher = codes.provenance.teacher
            log.info("actions: latent, the codes of store %s (%s, window %d)", cfg.cache, teacher.name,
                     teacher.params["window"])
            if not teacher.real_teacher:
                log.warning("the latent actions of store %s were made with random weights: not a real latent action "
                            "model (demos only)", cfg.cache)
            source = StoreCodes(self.paired.cache, self.paired.camera, cfg.verify_checksums)
            return LatentActions(source, self.tokenizer.act_ids), codes
        column = cfg.action_column or "action"
        log.info("actions: OpenVLA's 256 bins of dataset column %r%s", column,
                 "" if cfg.actions else " (the store holds no latent actions)")
        # A resumed run keeps its bins even if the dataset's statistics moved since (the dataset grew).
        low, high = checkpoint["action_bounds"] if checkpoint is not None else action_bounds(self.paired.root, column)
        return BinnedActions(column, self.tokenizer.bins_start, tuple(low), tuple(high)), None

    def setup_model(self) -> None:
        cfg = self.config
        if cfg.init_from is not None and (Path(cfg.init_from) / EARLY_FUSION_FILE).exists():
            raise ConfigError(f"--init-from {cfg.init_from} is an early-fusion student ({EARLY_FUSION_FILE}): its "
                              "forward is not UniVLA's, so its export cannot start another run (continue it with "
                              "--resume)")  # fmt: skip
        # A resumed run's tensors are in its checkpoint's sharded training state: only the layout is built here (on
        # the meta device, from the checkpoint's config.json), sharded, then filled by load_training_state.
        resuming = self.checkpoint_path is not None
        student = make_student(cfg.preset, self.checkpoint_path or cfg.init_from, self.tokenizer.size,
                               self.tokenizer.pad_id, layout_only=resuming)
        with torch.device("meta") if resuming else contextlib.nullcontext():
            self.model = self.objective(student)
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

    def objective(self, student: UniVLA) -> torch.nn.Module:
        """The module trained: the student inside the recipe's objective (built on the meta device when resuming)."""
        cfg = self.config
        if cfg.freeze_vision:
            student.vision_backbone.requires_grad_(False)
        return GladModel(student, self.paired.feature_dim, cfg.align_layer, cfg.distill_weight, cfg.distill_loss,
                         cfg.fusion)

    batch_keys = ("pixels", "input_ids", "attention_mask", "labels", "targets")  # the objective's arguments

    def on_device(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        batch = self.read_targets(batch)
        moved = {k: batch[k].to(self.env.device, non_blocking=True) for k in self.batch_keys}
        moved["targets"] = self.read_targets.decode(moved["targets"])
        if "boxes" in batch:  # an augmented or centre-cropped image: its target resampled to the region it shows
            moved["targets"] = crop_targets(moved["targets"], self.paired.grid, batch["boxes"])
        return moved

    def export_files(self, whole: dict[str, torch.Tensor], folder: Path) -> None:
        """The student in UniVLA's layout; an early-fusion student's fusion beside it (UniVLA's code ignores it,
        and glad-train refuses such a folder as --init-from: the student alone is not what was trained)."""
        super().export_files(whole, folder)
        if self.config.fusion == "early":
            torch.save({k[len("fusion."):]: v for k, v in whole.items() if k.startswith("fusion.")},
                       folder / EARLY_FUSION_FILE)  # fmt: skip

    def checkpoint_contents(self) -> dict[str, Any]:
        bounds = (self.actions.low, self.actions.high) if isinstance(self.actions, BinnedActions) else None
        return {
            "tokenizer": self.tokenizer.fingerprint,
            "action_bounds": bounds,
            "split": self.split,
            "inputs": self.inputs,
            "action_mode": self.action_mode,
        }


def _rows_identity(store: FeatureStore) -> dict[str, Any]:
    """What decides the values of a store array's rows: its teacher and its rows' shape and type (not how they are
    sharded or compressed)."""
    values = ("layout.array", "layout.row_shape", "layout.dtype")
    return {k: v for k, v in store.provenance.identity().items() if k.startswith("teacher.") or k in values}


def pretrain(config: PretrainConfig) -> PretrainResult:
    """Run (or resume) GLaD pretraining as ``config`` describes; return the metrics of this invocation."""
    return PretrainRecipe(config).run()
