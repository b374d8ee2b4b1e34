"""GLaD pretraining from cached targets: the UniVLA student, the store's targets beside the dataset's frames, and
the GLaD objective, on the shared training skeleton (``glad_train.train.trainer``).

The teacher never runs: targets come from the feature store, and nothing here imports featcache's teacher code.
``build_data`` takes the recipe's samples (``Samples``: the action tokens and which frames are samples) from a
function, so post-training composes it with its own instead of overriding it.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from featcache import LATENT_ACTIONS, DatasetInfo, FeatureStore
from glad_train.config import PretrainConfig, RunConfig
from glad_train.data import (
    ActionTokens,
    BinnedActions,
    Collate,
    ColumnCodes,
    EpochBatchSampler,
    GladDataset,
    LatentActions,
    PairedData,
    PairedSpec,
    StoreCodes,
    StudentView,
    TargetReader,
    UniVLATokenizer,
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
from glad_train.data.tokens import NUM_BINS
from glad_train.errors import ConfigError, DataMismatchError
from glad_train.model import PATCH_GRID, GladModel, GladOutput, UniVLA, make_student, rebuild_buffers
from glad_train.train.checkpoint import Exporter, check_init_from, check_resumable, export_student
from glad_train.train.distributed import DistEnv
from glad_train.train.parallel import Parallel
from glad_train.train.trainer import DataParts, ModelParts, Recipe, RunResult, Trainer

__all__ = ["EARLY_FUSION_FILE", "PRETRAIN", "PretrainData", "Samples", "build_data", "build_student_objective",
           "pretrain"]

log = logging.getLogger("glad_train")
EARLY_FUSION_FILE = "early_fusion.pt"
BATCH_KEYS = ("pixels", "input_ids", "attention_mask", "labels", "targets")  # the GLaD objective's arguments


@dataclass(kw_only=True)
class Samples:
    """What a recipe's samples are, besides a frame and its target: the action tokens, and which frames are
    samples."""

    actions: ActionTokens
    action_mode: str  # latent or bins
    codes: FeatureStore | None  # the store's latent actions, where the codes come from there
    frames: Callable[[DatasetInfo, list[int]], np.ndarray]  # the sample frames of these episodes
    item_extras: dict[str, Any] = field(default_factory=dict)  # what else its items carry (GladDataset's keywords)
    drawn_per_epoch: bool = False  # whether items draw something anew each epoch besides the augmentation
    batch_keys: tuple[str, ...] = BATCH_KEYS  # the objective's arguments
    checkpoint_contents: dict[str, Any] = field(default_factory=dict)  # what else a checkpoint carries
    actions_from: dict[str, Any] = field(default_factory=dict)  # where the action tokens come from (the start line)
    aligned: bool | None = None  # a recipe whose alignment may be off: whether it is on (off: no targets read)


SamplesOf = Callable[[RunConfig, PairedData, UniVLATokenizer, "dict[str, Any] | None"], Samples]


@dataclass(kw_only=True)
class PretrainData(DataParts):
    """The data parts, and what the objective and the exporter read of them."""

    paired: PairedData
    tokenizer: UniVLATokenizer
    samples: Samples
    train_data: GladDataset
    read_targets: TargetReader


def pretrain_samples(cfg: RunConfig, paired: PairedData, tokenizer: UniVLATokenizer,
                     checkpoint: dict[str, Any] | None) -> Samples:  # fmt: skip
    """Every frame a sample; its action tokens latent codes (of the store or a column) or OpenVLA's bins."""
    mode = cfg.action_mode(store_has_codes=LATENT_ACTIONS in paired.store.arrays)
    actions, codes, actions_from = _actions(cfg, mode, paired, tokenizer, checkpoint)
    return Samples(actions=actions, action_mode=mode, codes=codes, frames=frames_of, actions_from=actions_from)


def _actions(cfg: RunConfig, mode: str, paired: PairedData, tokenizer: UniVLATokenizer,
             checkpoint: dict[str, Any] | None) -> tuple[ActionTokens, FeatureStore | None, dict[str, Any]]:
    """The action tokens, the store's latent actions where the codes come from there, and where they come from."""
    if mode == "latent":
        if cfg.action_column is not None:
            column_codes = ColumnCodes(cfg.action_column)
            column_codes.check(paired.root)
            return (LatentActions(column_codes, tokenizer.act_ids), None,
                    {"kind": "latent codes", "column": cfg.action_column})  # fmt: skip
        codes = open_latent_actions(paired, cfg.verify_checksums)
        teacher = codes.provenance.teacher
        if not teacher.real_teacher:
            log.warning("the latent actions of store %s were made with random weights: not a real latent action "
                        "model (demos only)", cfg.cache)
        source = StoreCodes(paired.cache, paired.camera, cfg.verify_checksums)
        return (LatentActions(source, tokenizer.act_ids), codes,
                {"kind": "latent codes", "array": LATENT_ACTIONS, "teacher": teacher.name,
                 "window": teacher.params["window"]})  # fmt: skip
    column = cfg.action_column or "action"
    # A resumed run keeps its bins even if the dataset's statistics moved since (the dataset grew).
    low, high = checkpoint["action_bounds"] if checkpoint is not None else action_bounds(paired.root, column)
    return (BinnedActions(column, tokenizer.bins_start, tuple(low), tuple(high)), None,
            {"kind": "bins", "bins": NUM_BINS, "column": column})  # fmt: skip


def _trains_on_text(trains_on: dict[str, Any]) -> str:
    """The start line: what a run trains on, in words."""
    actions, targets = trains_on["actions"], trains_on["targets"]
    if actions["kind"] == "bins":
        action_text = f"OpenVLA's {actions['bins']} bins of dataset column {actions['column']!r}"
    elif "column" in actions:
        action_text = f"latent codes of dataset column {actions['column']!r}"
    else:
        action_text = f"latent codes of array {actions['array']} ({actions['teacher']}, window {actions['window']})"
    if "chunks" in actions:
        action_text += f", chunks of column {actions['chunks']!r}"
    text = (f"training on camera {trains_on['camera']!r} (of {', '.join(trains_on['cameras'])}): "
            f"{trains_on['train']['episodes']} episodes, {trains_on['train']['samples']} samples; validation "
            f"{trains_on['validation']['episodes']} episodes, {trains_on['validation']['samples']} samples; "
            f"actions: {action_text}; targets: the {targets['array']} array of store {trains_on['store']} (teacher "
            f"{targets['teacher']}, layer {targets['layer']}, {targets['encoding']})")  # fmt: skip
    if "alignment" in trains_on:
        text += f"; alignment {'on' if trains_on['alignment'] else 'off (--no-align): targets not read'}"
    return text


def build_data(cfg: RunConfig, env: DistEnv, checkpoint: dict[str, Any] | None,
               samples_of: SamplesOf = pretrain_samples) -> PretrainData:  # fmt: skip
    """The store's targets beside the dataset's frames, split, sampled and loaded; ``samples_of`` says what the
    samples are."""
    log.info("store: opening %s and checking it against its dataset", cfg.cache)
    paired = open_paired(cfg.cache, cfg.root, cfg.camera, cfg.verify_checksums, cfg.target_array)
    cameras = paired.store.cameras
    if cfg.camera is None and len(cameras) > 1:
        log.warning("store %s holds cameras %s: training on %r, the first (choose with --camera)", cfg.cache,
                    ", ".join(cameras), paired.camera)  # fmt: skip
    if paired.grid != PATCH_GRID:
        rows, cols = PATCH_GRID
        raise DataMismatchError(
            f"store {cfg.cache} holds a {paired.grid[0]}x{paired.grid[1]} teacher grid ({paired.num_patches} "
            f"patches); the UniVLA student sees {rows}x{cols} patches ({rows * cols} image tokens): extract with "
            f"--grid {rows}x{cols}"
        )
    train_val = split_episodes(len(paired.info.episodes), cfg.val_episodes)  # checked before the samples are read
    log.info("dataset: the samples of %s, camera %r", paired.root, paired.camera)
    tokenizer = load_tokenizer(cfg.tokenizer)
    samples = samples_of(cfg, paired, tokenizer, checkpoint)
    codes = samples.codes
    # What made every array the run reads: a resume refuses targets or codes rebuilt since by another teacher.
    inputs = {cfg.target_array: _rows_identity(paired.store), LATENT_ACTIONS: codes and _rows_identity(codes)}
    if codes is not None:
        left_out = {q.episode for q in codes.quarantine if q.camera == paired.camera}
        paired = replace(paired, quarantined=paired.quarantined | left_out)
    view = StudentView(teacher_crop(*paired.frame_shape, paired.preprocessing))
    spec = PairedSpec(paired.root, paired.cache, paired.camera, view, cfg.verify_checksums, cfg.target_array)
    train_eps, val_eps = map(paired.usable, train_val)
    if paired.quarantined:
        log.warning("leaving out quarantined episodes %s (no targets or latent actions for %s)",
                    sorted(paired.quarantined), paired.camera)
    train_frames, val_frames = samples.frames(paired.info, train_eps), samples.frames(paired.info, val_eps)
    for store in [s for s in (paired.store, codes) if s is not None]:
        check_rows_written(paired, train_frames, store)
        check_rows_written(paired, val_frames, store)
    collate = Collate(tokenizer.pad_id)
    pin = env.device.type == "cuda"
    augment = UniVLAAugment(cfg.seed) if cfg.image_aug == "univla" else None
    sampler = EpochBatchSampler(len(train_frames), cfg.batch_size, cfg.seed, env.rank, env.world_size,
                                with_epoch=augment is not None or samples.drawn_per_epoch)  # fmt: skip
    train_data = GladDataset(spec, train_frames, tokenizer, samples.actions, with_targets=False, augment=augment,
                             **samples.item_extras)  # fmt: skip
    read_targets = TargetReader(paired.cache, paired.camera, cfg.verify_checksums, pin, array=cfg.target_array)
    loader = make_loader(train_data, sampler, collate, cfg.num_workers, pin)
    val_loader = None
    if len(val_frames):
        val_sampler = EpochBatchSampler(len(val_frames), cfg.batch_size, cfg.seed, env.rank, env.world_size,
                                        shuffle=False, drop_last=False)  # fmt: skip
        val_data = GladDataset(spec, val_frames, tokenizer, samples.actions, with_targets=False,
                               eval_crop=cfg.eval_crop, **samples.item_extras)  # fmt: skip
        val_loader = make_loader(val_data, val_sampler, collate, 0, pin)
    split = {"train_episodes": train_eps, "val_episodes": val_eps,
             "train_frames": len(train_frames), "val_frames": len(val_frames)}  # fmt: skip
    if checkpoint is not None:
        check_resumable(checkpoint, cfg, env.world_size, tokenizer.fingerprint, split, inputs, samples.action_mode)
    teacher = paired.store.provenance.teacher
    trains_on = {"store": cfg.cache, "camera": paired.camera, "cameras": list(cameras),
                 "train": {"episodes": len(train_eps), "samples": len(train_frames)},
                 "validation": {"episodes": len(val_eps), "samples": len(val_frames)},
                 "actions": samples.actions_from,
                 "targets": {"array": cfg.target_array, "teacher": teacher.name, "layer": teacher.params.get("layer"),
                             "encoding": paired.store.layout.stored_dtype}}  # fmt: skip
    if samples.aligned is not None:
        trains_on["alignment"] = samples.aligned
    if env.is_main:
        log.info("%s", _trains_on_text(trains_on))
    bounds = (samples.actions.low, samples.actions.high) if isinstance(samples.actions, BinnedActions) else None
    contents = {"tokenizer": tokenizer.fingerprint, "action_bounds": bounds, "split": split, "inputs": inputs,
                "action_mode": samples.action_mode} | samples.checkpoint_contents  # fmt: skip

    def on_device(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if samples.aligned is False:
            return {k: batch[k].to(env.device, non_blocking=True) for k in samples.batch_keys}
        batch = read_targets(batch)
        moved = {k: batch[k].to(env.device, non_blocking=True) for k in samples.batch_keys}
        moved["targets"] = read_targets.decode(moved["targets"])
        if "boxes" in batch:  # an augmented or centre-cropped image: its target resampled to the region it shows
            moved["targets"] = crop_targets(moved["targets"], paired.grid, batch["boxes"])
        return moved

    return PretrainData(sampler=sampler, loader=loader, val_loader=val_loader, on_device=on_device,
                        batch_size_of=lambda batch: batch["pixels"].shape[0], checkpoint_contents=contents,
                        trains_on=trains_on,
                        paired=paired, tokenizer=tokenizer, samples=samples, train_data=train_data,
                        read_targets=read_targets)  # fmt: skip


def build_student_objective(cfg: RunConfig, env: DistEnv, checkpoint_path: Path | None, tokenizer: UniVLATokenizer,
                            objective: Callable[[UniVLA], nn.Module]) -> ModelParts:  # fmt: skip
    """The student inside ``objective``, placed on the processes: from ``--init-from`` (or the preset's random
    initialisation), or, resuming, only its layout, filled from the checkpoint's sharded training state."""
    if cfg.init_from is not None and (Path(cfg.init_from) / EARLY_FUSION_FILE).exists():
        raise ConfigError(f"--init-from {cfg.init_from} is an early-fusion student ({EARLY_FUSION_FILE}): its "
                          "forward is not UniVLA's, so its export cannot start another run (continue it with "
                          "--resume)")  # fmt: skip
    resuming = checkpoint_path is not None
    if cfg.init_from is not None and not resuming:
        check_init_from(cfg.init_from, env)
    log.info("model: the %s student%s", cfg.preset, f" from {checkpoint_path}" if resuming else
             f" from {cfg.init_from}" if cfg.init_from else ", randomly initialised")  # fmt: skip
    # A resumed run's tensors are in its checkpoint's sharded training state: only the layout is built here (on
    # the meta device, from the checkpoint's config.json), sharded, then filled by load_training_state.
    student = make_student(cfg.preset, checkpoint_path or cfg.init_from, tokenizer.size, tokenizer.pad_id,
                           layout_only=resuming)  # fmt: skip
    with torch.device("meta") if resuming else contextlib.nullcontext():
        model = objective(student)
    use_bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and env.device.type == "cuda")
    parallel = Parallel.create(cfg.strategy, env, cfg.shard_size)
    parallel.prepare(model, bf16=use_bf16, activation_checkpointing=cfg.activation_checkpointing)
    if resuming:
        model.to_empty(device=env.device)
        rebuild_buffers(model.student, env.device)
    elif not parallel.sharded:  # fully_shard has moved its units to the mesh's device
        model.to(env.device)
    # bf16 is autocast's on top of FSDP's bf16 parameters too, as OpenVLA trains: it keeps softmax and the
    # losses in fp32.
    autocast = (lambda: torch.autocast(env.device.type, dtype=torch.bfloat16)) if use_bf16 else contextlib.nullcontext
    return ModelParts(model, parallel, autocast)


def _build_model(cfg: RunConfig, env: DistEnv, data: PretrainData, checkpoint_path: Path | None) -> ModelParts:
    def objective(student: UniVLA) -> nn.Module:
        if cfg.freeze_vision:
            student.vision_backbone.requires_grad_(False)
        return GladModel(student, data.paired.feature_dim, cfg.align_layer, cfg.distill_weight, cfg.distill_loss,
                         cfg.fusion)

    return build_student_objective(cfg, env, checkpoint_path, data.tokenizer, objective)


def _exporter(cfg: RunConfig, data: PretrainData, model: nn.Module) -> Exporter:
    """The student in UniVLA's layout; an early-fusion student's fusion beside it (UniVLA's code ignores it, and
    glad-train refuses such a folder as --init-from: the student alone is not what was trained)."""

    def export(whole: dict[str, torch.Tensor], folder: Path) -> None:
        export_student(whole, model.student.config, folder)
        if cfg.fusion == "early":
            torch.save({k[len("fusion."):]: v for k, v in whole.items() if k.startswith("fusion.")},
                       folder / EARLY_FUSION_FILE)  # fmt: skip

    return export


def _rows_identity(store: FeatureStore) -> dict[str, Any]:
    """What decides the values of a store array's rows: its teacher and its rows' shape and type (not how they are
    sharded or compressed)."""
    values = ("layout.array", "layout.row_shape", "layout.dtype")
    return {k: v for k, v in store.provenance.identity().items() if k.startswith("teacher.") or k in values}


PRETRAIN = Recipe(title="pretrain", loss_terms=GladOutput.loss_terms(), build_data=build_data,
                  build_model=_build_model, exporter=_exporter)  # fmt: skip


def pretrain(config: PretrainConfig) -> RunResult:
    """Run (or resume) GLaD pretraining as ``config`` describes; return the metrics of this invocation."""
    return Trainer(config, PRETRAIN).run()
