"""GLaD's second stage: UniVLA's LIBERO post-training plus the alignment term, from the cache only (no teacher, no
latent action model at training time), on the shared training skeleton.

The student (from ``--init-from``: a pretrained GLaD or UniVLA checkpoint) gets LoRA on UniVLA's module set; UniVLA's
action decoder and the alignment head are trained in full. Samples are ``glad_train.data.chunks``'s, given to
pretraining's ``build_data`` as this recipe's ``Samples``; the objective is ``glad_train.model.posttrain``'s. Each
export (the end, and every ``--save-every`` steps) is a checkpoint folder holding what UniVLA's evaluation loads: the
merged model in the Hugging Face layout, ``action_decoder.pt`` and ``dataset_statistics.json``; besides them the peft
adapter (``adapter/``) and the alignment head (``alignment_head.pt``).
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from featcache import LATENT_ACTIONS, DatasetInfo
from glad_train.config import PosttrainConfig
from glad_train.data import (
    ACTION_DIM,
    GRIPPER,
    ActionStatistics,
    LatentActions,
    PairedData,
    PosttrainSamples,
    StoreCodes,
    UniVLATokenizer,
    chunk_frames,
    open_latent_actions,
    read_actions,
    univla_gripper,
)
from glad_train.errors import ConfigError
from glad_train.model import ActionDecoder, UniVLA, apply_lora, load_action_decoder
from glad_train.model.posttrain import PosttrainModel, PosttrainOutput
from glad_train.model.univla import save_univla_state, split_lora_state
from glad_train.train.checkpoint import Exporter
from glad_train.train.distributed import DistEnv
from glad_train.train.recipes.pretrain import PretrainData, Samples, build_data, build_student_objective
from glad_train.train.trainer import ModelParts, Recipe, RunResult, Trainer

__all__ = ["ADAPTER_DIR", "ALIGNMENT_FILE", "DECODER_FILE", "POSTTRAIN", "STATISTICS_FILE", "posttrain"]

log = logging.getLogger("glad_train")

ADAPTER_DIR = "adapter"
DECODER_FILE = "action_decoder.pt"
ALIGNMENT_FILE = "alignment_head.pt"
STATISTICS_FILE = "dataset_statistics.json"


@dataclass(kw_only=True)
class ChunkSamples(Samples):
    """Post-training's samples: chunks of normalised actions, and the statistics and key its exports name."""

    statistics: ActionStatistics
    dataset_name: str


def _chunk_samples(cfg: PosttrainConfig, paired: PairedData, tokenizer: UniVLATokenizer,
                   checkpoint: dict[str, Any] | None) -> ChunkSamples:  # fmt: skip
    """The target codes from the store's latent actions of the run's window, and the normalised action chunks."""
    if cfg.action_column is not None and LATENT_ACTIONS not in paired.store.arrays:
        raise ConfigError("post-training reads the target codes and their history from the store's latent "
                          "actions; --action-column names the continuous actions here")  # fmt: skip
    codes = open_latent_actions(paired, cfg.verify_checksums, window=cfg.window)
    window = codes.provenance.teacher.params.get("window")
    if window != cfg.window:
        raise ConfigError(
            f"store {cfg.cache} holds latent actions of window {window}; post-training with --window "
            f"{cfg.window} pairs frame t with frame t + {cfg.window - 1}: extract them with `featcache extract "
            f"--teacher univla-lam --lam-window {cfg.window} --out {cfg.cache}` into another store"
        )
    column = cfg.action_column or "action"
    actions = read_actions(paired.root, column, paired.info.num_frames)
    gripper = cfg.gripper
    if gripper == "auto":  # LIBERO's raw -1 open / +1 close has negative values; a column already 1 = open not
        gripper = "raw" if actions[:, GRIPPER].min() < 0 else "open-is-one"
        log.info("actions: the gripper column is %s", "LIBERO's raw -1/+1 (made 1 = open)" if gripper == "raw"
                 else "already 1 = open (left as it is)")  # fmt: skip
    if gripper == "raw":
        actions = univla_gripper(actions)
    if checkpoint is not None:  # a resumed run keeps its statistics, whatever the dataset holds now
        statistics = ActionStatistics.from_dict(checkpoint["action_statistics"])
    else:
        statistics = ActionStatistics.of(actions, len(paired.info.episodes))
    if checkpoint is not None:  # a resumed run keeps the key its exports were written under
        dataset_name = checkpoint["dataset_name"]
    else:
        dataset_name = cfg.dataset_name or _dataset_name(paired.store.provenance.dataset)
    starts = np.repeat([e.start for e in paired.info.episodes], [e.length for e in paired.info.episodes])
    source = StoreCodes(paired.cache, paired.camera, cfg.verify_checksums)
    chunks = PosttrainSamples(statistics.normalise(actions).astype(np.float32), starts.astype(np.int64), source,
                              cfg.window, cfg.seed)  # fmt: skip

    def frames(info: DatasetInfo, episodes: list[int]) -> np.ndarray:
        found = chunk_frames(info, episodes, cfg.window)
        if episodes and not len(found):
            raise ConfigError(f"no episode of {paired.root} in this split has the {cfg.window} frames of one "
                              f"action chunk (--window {cfg.window})")  # fmt: skip
        return found

    return ChunkSamples(
        actions=LatentActions(source, tokenizer.act_ids), action_mode="latent", codes=codes, frames=frames,
        item_extras={"posttrain": chunks},
        drawn_per_epoch=True,  # the history prompt, drawn from (seed, epoch, frame)
        batch_keys=("pixels", "input_ids", "attention_mask", "labels", "actions")
        + (() if cfg.no_align else ("targets",)),  # --no-align: the objective reads no targets
        checkpoint_contents={"action_statistics": asdict(statistics), "dataset_name": dataset_name},
        actions_from={"kind": "latent codes", "array": LATENT_ACTIONS, "teacher": codes.provenance.teacher.name,
                      "window": window, "chunks": column},
        aligned=not cfg.no_align,
        statistics=statistics, dataset_name=dataset_name,
    )  # fmt: skip


def _build_data(cfg: PosttrainConfig, env: DistEnv, checkpoint: dict[str, Any] | None) -> PretrainData:
    return build_data(cfg, env, checkpoint, samples_of=_chunk_samples)


def _build_model(cfg: PosttrainConfig, env: DistEnv, data: PretrainData, checkpoint_path: Path | None
                 ) -> ModelParts:  # fmt: skip
    def objective(student: UniVLA) -> nn.Module:
        width = student.language_model.config.hidden_size
        student = apply_lora(student, cfg.lora_rank)
        if cfg.init_decoder is not None and checkpoint_path is None:
            decoder = load_action_decoder(cfg.init_decoder, cfg.window)
            reads = decoder.visual_pool.projection.in_features
            if reads != width:
                raise ConfigError(f"--init-decoder {cfg.init_decoder} reads {reads}-wide states; the student's are "
                                  f"{width}")  # fmt: skip
        else:
            decoder = ActionDecoder(width, cfg.decoder_width, cfg.window, ACTION_DIM)
        teacher_dim = None if cfg.no_align else data.paired.feature_dim  # --no-align: no alignment head
        return PosttrainModel(student, decoder, teacher_dim, data.tokenizer.pad_id, cfg.distill_weight,
                              cfg.distill_loss)  # fmt: skip

    return build_student_objective(cfg, env, checkpoint_path, data.tokenizer, objective)


def _exporter(cfg: PosttrainConfig, data: PretrainData, model: nn.Module) -> Exporter:
    samples = cast(ChunkSamples, data.samples)  # what _build_data's samples are

    def export(whole: dict[str, torch.Tensor], folder: Path) -> None:
        """The merged student (UniVLA's Hugging Face layout), the adapter, the decoder, the alignment head and the
        statistics, into checkpoint ``folder`` (which is renamed into place whole)."""
        lora = model.student.peft_config["default"]
        part = lambda prefix: {k[len(prefix):]: v for k, v in whole.items() if k.startswith(prefix)}  # noqa: E731
        merged, adapter = split_lora_state(part("student."), lora.lora_alpha / lora.r)
        save_univla_state(model.student.config, merged, folder)
        (folder / ADAPTER_DIR).mkdir()
        lora.save_pretrained(folder / ADAPTER_DIR)
        save_file({k: v.contiguous() for k, v in adapter.items()}, folder / ADAPTER_DIR / "adapter_model.safetensors")
        torch.save(part("decoder."), folder / DECODER_FILE)
        if not cfg.no_align:  # without alignment there is no head, trained or not
            torch.save(part("align."), folder / ALIGNMENT_FILE)
        statistics = samples.statistics.to_univla(samples.dataset_name)
        (folder / STATISTICS_FILE).write_text(json.dumps(statistics, indent=2) + "\n")
        if cfg.init_from is not None:
            _copy_processor_files(Path(cfg.init_from), folder)

    return export


# What a UniVLA folder holds besides its weights and config: the processor, the tokenizer and the modeling code,
# which UniVLA's evaluation loads from the same folder (AutoProcessor, trust_remote_code).
_PROCESSOR_SUFFIXES = (".json", ".py", ".model", ".txt")
_NOT_CARRIED = {"config.json", "model.safetensors.index.json", "manifest.json", STATISTICS_FILE, "adapter_config.json"}


def _copy_processor_files(source: Path, folder: Path) -> None:
    for path in sorted(source.iterdir()):
        if path.is_file() and path.suffix in _PROCESSOR_SUFFIXES and path.name not in _NOT_CARRIED:
            shutil.copy2(path, folder / path.name)


def _dataset_name(dataset: Any) -> str:
    """The default key of ``dataset_statistics.json``: a hub dataset's repo name, a local one's folder name (not a
    hub cache's commit folder)."""
    if dataset.repo_id and not dataset.repo_id.startswith("local/"):
        return dataset.repo_id.rpartition("/")[2]
    return Path(dataset.root).name


POSTTRAIN = Recipe(title="posttrain", loss_terms=PosttrainOutput.loss_terms(), build_data=_build_data,
                   build_model=_build_model, exporter=_exporter, export_every=lambda cfg: cfg.save_every)  # fmt: skip


def posttrain(config: PosttrainConfig) -> RunResult:
    """Run (or resume) GLaD post-training as ``config`` describes; return the metrics of this invocation."""
    return Trainer(config, POSTTRAIN).run()
