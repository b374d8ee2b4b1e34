"""What every training run is made of: frozen, typed records, checked once and saved inside every checkpoint.

The options are the fields, defined once (``glad_train.config.fields.option``): each recipe's command-line options
are built from its config's fields by ``featcache.click_options``, and each field declares its own range, whether a
resumed run may change it and what a checkpoint from before it trained with. The fields come in groups every recipe
shares (the source, the student, the objective, the data, the optimisation, the bookkeeping, the processes), put
together, in that order, as ``RunConfig``; a recipe's config (``PretrainConfig``, ``PosttrainConfig``) adds its own.
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

from featcache import ARRAY_KINDS
from glad_train.config.fields import check_fields, option
from glad_train.config.presets import IMAGE_AUG_DEFAULT, OptimName, OptimPreset, Schedule, optim_preset
from glad_train.errors import ConfigError

__all__ = ["TARGET_ARRAYS", "ActionMode", "Fusion", "RunConfig", "Strategy"]

Preset = Literal["tiny", "univla-7b"]
DistillLoss = Literal["mse", "cosine"]
ActionMode = Literal["latent", "bins"]
Precision = Literal["auto", "bf16", "fp32"]
Strategy = Literal["ddp", "fsdp", "hsdp"]
ReportTo = Literal["jsonl", "tensorboard"]
ImageAug = Literal["none", "univla"]
Fusion = Literal["late", "early"]
# The store's arrays a student distils: every kind of patch features (featcache.arrays), one row per image patch.
TARGET_ARRAYS = tuple(name for name, kind in ARRAY_KINDS.items() if kind.dimension_names[1:] == ("patch", "channel"))


def _preset_augmentation(saved: dict[str, Any]) -> str | None:
    """A checkpoint from before --image-aug trained with its preset's default."""
    return IMAGE_AUG_DEFAULT.get(saved.get("preset", "tiny"))


@dataclass(frozen=True)
class SourceFields:
    """The store and the dataset beside it."""

    cache: str = option(MISSING, "The feature store (featcache extract --out).", "--cache", metavar="STORE")
    root: str | None = option(None, "The dataset (LeRobot or RLDS). Default: the root in the store's provenance.",
                              "--root", metavar="DIR", resume="checked")
    camera: str | None = option(None, "Camera to train on. Default: the store's first camera.", "--camera")


@dataclass(frozen=True)
class StudentFields:
    """The student and where it starts from."""

    preset: Preset = option("tiny", "Student: tiny (UniVLA's layout at toy sizes, CPU) or univla-7b (UniVLA's "
                            "release, from --init-from).", "--preset")
    init_from: str | None = option(None, "Start from this UniVLA checkpoint folder (Hugging Face layout: the "
                                   "released qwbu/univla-7b, or a glad-train checkpoint). Needed by univla-7b.",
                                   "--init-from", metavar="DIR", resume="safe")
    tokenizer: str | None = option(None, "Local LLaMA-2 tokenizer folder, extended with <PAD> and <ACT_0>..<ACT_15> "
                                   "as UniVLA does. Needed by univla-7b; tiny's default: a byte tokenizer.",
                                   "--tokenizer", metavar="PATH", resume="checked")
    freeze_vision: bool = option(False, "Keep the vision towers fixed.", "--freeze-vision")


@dataclass(frozen=True)
class ObjectiveFields:
    """The GLaD objective: the targets, where they are aligned, and the action tokens."""

    target_array: str = option("features", "The store array of geometry targets: features (VGGT's) or "
                               "pi3_features (featcache extract --teacher pi3).", "--target-array",
                               choices=TARGET_ARRAYS, before="features")
    fusion: Fusion = option("late", "late: align the LLM's hidden states at the image tokens (GLaD); early: align "
                            "the fused DINOv2+SigLIP patch features (the projector's input) and add the aligned "
                            "features back to them, by a learned weight, before the projector (docs/training.md).",
                            "--fusion", before="late")
    distill_weight: float = option(1.0, "λ in CE + λ·distill.", "--distill-weight", minimum=0)
    distill_loss: DistillLoss = option("mse", "Distance between the aligned states and the teacher's features.",
                                       "--distill-loss")
    align_layer: int | None = option(None, "Align hidden_states[K] at the image tokens: the output of LLaMA block K "
                                     "(the last block's is after the final norm). Default: the last.",
                                     "--align-layer", metavar="K")
    actions: ActionMode | None = option(None, "latent: UniVLA's four <ACT_k> tokens per frame, codes from the "
                                        "store's latent actions (featcache extract --teacher univla-lam) or from "
                                        "--action-column; bins: OpenVLA's 256 bins of a continuous column. "
                                        "Default: latent where the store holds latent actions or --action-column "
                                        "is given, bins otherwise.", "--actions")
    action_column: str | None = option(None, "Dataset column of the actions: four codes 0..15 per frame (latent), "
                                       "or a continuous vector (bins; default 'action').", "--action-column",
                                       metavar="COLUMN")

    def action_mode(self, store_has_codes: bool) -> ActionMode:
        """``--actions``, its default resolved: latent (UniVLA's objective) with an ``--action-column`` or where the
        store holds latent-action codes; bins otherwise."""
        if self.actions is not None:
            return self.actions
        return "latent" if self.action_column is not None or store_has_codes else "bins"


@dataclass(frozen=True)
class DataFields:
    """The split, the images and how they are loaded."""

    val_episodes: float = option(0.0, "Validation split: the last N episodes, or a fraction (< 1) of them.",
                                 "--val-episodes", metavar="N|FRACTION", minimum=0)
    image_aug: ImageAug | None = option(None, "Training images: univla: UniVLA's augmentation (a random square crop "
                                        "of 90 % of the area, resized back, then colour jitter), the cached target "
                                        "resampled to the same crop; none: as they are. Default: univla for "
                                        "univla-7b, none for tiny.", "--image-aug", before=_preset_augmentation)
    eval_crop: bool = option(False, "Validate on the centre 90 % of each image (as UniVLA evaluates), the target "
                             "cropped to match.", "--eval-crop", resume="safe")
    num_workers: int = option(0, "DataLoader workers (spawned).", "--num-workers", minimum=0, resume="safe")
    verify_checksums: bool = option(True, "Check each store shard's sha256 against its record on first read.",
                                    "--verify-checksums/--no-verify-checksums", resume="safe")


@dataclass(frozen=True)
class OptimFields:
    """AdamW and its schedule: a preset, and this run's overrides of it."""

    optim_preset: OptimName = option("default", "paper: GLaD's pretraining learning rate 5e-7, constant.",
                                     "--optim-preset")
    steps: int = option(100, "Optimizer steps in all.", "--steps", minimum=1, resume="safe")
    batch_size: int = option(8, "Samples per micro-batch, per process.", "--batch-size", minimum=1, resume="checked")
    grad_accum: int = option(1, "Micro-batches per optimizer step.", "--grad-accum", minimum=1)
    lr: float | None = option(None, "Peak learning rate (default: the optimiser preset's).", "--lr")
    weight_decay: float | None = option(None, "AdamW weight decay (default: the preset's).", "--weight-decay",
                                        minimum=0)
    warmup_steps: int | None = option(None, "Linear warm-up steps (default: the preset's).", "--warmup-steps",
                                      minimum=0)
    schedule: Schedule | None = option(None, "After warm-up (default: the preset's).", "--schedule")
    clip_grad: float | None = option(None, "Gradient-norm clip (default: the preset's, 1.0).", "--clip-grad")

    @property
    def optim(self) -> OptimPreset:
        """The optimiser preset with this run's explicit overrides applied."""
        preset = optim_preset(self.optim_preset, self.preset)
        overrides = {
            "lr": self.lr,
            "weight_decay": self.weight_decay,
            "warmup_steps": self.warmup_steps,
            "schedule": self.schedule,
            "clip_grad": self.clip_grad,
        }
        return replace(preset, **{k: v for k, v in overrides.items() if v is not None})


# Fields a resumed run may change (resume="safe"): how long, where and how it reports and checks, how it is spread
# over processes (strategy, world size and activation checkpointing change the order of floating-point sums, not
# what is computed), --init-from (a resumed run's weights are its checkpoint's) and --eval-crop (the validation
# view, not what training computes); not what it computes (--image-aug among them). Fields it may change as long as
# what they stand for stays (resume="checked"): --root may move (the store checks the dataset's fingerprint and
# content wherever it is, and the split must be the checkpoint's), --tokenizer may move (its content fingerprint must
# be the checkpoint's), --batch-size may change with the number of processes (their product, the global
# micro-batch, must be the checkpoint's).
@dataclass(frozen=True)
class BookkeepingFields:
    """Where the run writes, how often, how it reports, and on what device."""

    out: str = option("glad-output", "Checkpoints, metrics.jsonl and loss_curve.png. Must be empty or absent "
                      "unless --resume or --overwrite.", "--out", metavar="DIR", resume="safe")
    overwrite: bool = option(False, "Start a new run in a used --out: its checkpoints, metrics and curve are "
                             "deleted first.", "--overwrite", resume="safe")
    checkpoint_every: int = option(0, "Steps between checkpoints (0: only at the end).", "--checkpoint-every",
                                   minimum=0, resume="safe")
    keep_checkpoints: int = option(0, "Keep only the newest N checkpoints (0: all).", "--keep-checkpoints",
                                   metavar="N", minimum=0, resume="safe")
    eval_every: int = option(0, "Steps between validations (0: only at the end).", "--eval-every",
                             minimum=0, resume="safe")
    log_every: int = option(1, "Steps between metrics records.", "--log-every", minimum=1, resume="safe")
    report_to: ReportTo = option("jsonl", "jsonl: metrics.jsonl; tensorboard: also TensorBoard events under "
                                 "OUT/tensorboard (the tensorboard extra).", "--report-to", resume="safe")
    resume: str | None = option(None, "Continue from a checkpoint folder; alone: the newest under --out.",
                                "--resume", is_flag=False, flag_value="latest", metavar="[CHECKPOINT]", resume="safe")
    stop_after: int | None = option(None, "End this invocation after that many steps (resume later), as a "
                                    "time-limited job would.", "--stop-after", resume="safe")
    seed: int = option(0, "Seed of the initialisation and of the data order.", "--seed")
    device: str = option("auto", "auto, cpu, cuda or cuda:N.", "--device", resume="safe")
    precision: Precision = option("auto", "auto: bf16 on CUDA (autocast; with FSDP also bf16 parameters, fp32 "
                                  "gradient reduction), fp32 on CPU.", "--precision")


@dataclass(frozen=True)
class ParallelFields:
    """Several processes: how the model is spread over them."""

    strategy: Strategy = option("ddp", "ddp: a full replica per process; fsdp: parameters, gradients and AdamW state "
                                "sharded over all processes (FSDP2, each vision and LLaMA block a unit); hsdp: "
                                "sharded within --shard-size processes, replicated across the groups.", "--strategy",
                                resume="safe")
    shard_size: int | None = option(None, "hsdp: processes a model is sharded over (default: the processes of a "
                                    "node, torchrun's LOCAL_WORLD_SIZE).", "--shard-size", metavar="N", resume="safe")
    activation_checkpointing: bool = option(False, "Recompute each LLaMA block's activations in the backward pass "
                                            "(non-reentrant) instead of keeping them.", "--activation-checkpointing",
                                            resume="safe")


@dataclass(frozen=True)
class RunConfig(ParallelFields, BookkeepingFields, OptimFields, DataFields, ObjectiveFields, StudentFields,
                SourceFields):
    """What every training run is made of (the recipes' configs extend it), its groups' fields in the order above.
    ``None`` fields take their value from the store, the model or the optimiser preset."""

    progress: bool | None = option(None, "A progress bar (default: on a terminal).", "--progress/--no-progress",
                                   resume="safe")
    plot: bool = option(True, "Draw loss_curve.png at the end (the plot extra: matplotlib).", "--plot/--no-plot",
                        resume="safe")
    extra: dict[str, Any] = field(default_factory=dict, compare=False,
                                  metadata={"resume": "safe"})  # free-form notes, saved with the run

    def __post_init__(self) -> None:
        if self.image_aug is None and self.preset in IMAGE_AUG_DEFAULT:
            # Resolved here, so that a checkpoint's config names the augmentation its run trained with.
            object.__setattr__(self, "image_aug", IMAGE_AUG_DEFAULT[self.preset])
        check_fields(self)
        if self.val_episodes >= 1 and self.val_episodes != int(self.val_episodes):
            raise ConfigError(f"--val-episodes is a count (>= 1) or a fraction (< 1), got {self.val_episodes}")
        if self.lr is not None and self.lr <= 0:
            raise ConfigError(f"--lr must be > 0, got {self.lr}")
        if self.clip_grad is not None and self.clip_grad <= 0:
            # clip_grad_norm_ with a negative bound flips every gradient: gradient ascent.
            raise ConfigError(f"--clip-grad must be > 0, got {self.clip_grad}")
        if self.align_layer is not None and self.align_layer < 1:
            raise ConfigError(f"--align-layer is a LLaMA block, 1 or more, got {self.align_layer}")
        if self.device != "auto" and self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"--device must be auto, cpu, cuda or cuda:N, got {self.device!r}")
        if self.preset == "univla-7b" and (self.init_from is None or self.tokenizer is None):
            # A random 7B student is never what GLaD trains, and building one costs minutes: refuse it up front.
            raise ConfigError("--preset univla-7b starts from UniVLA's checkpoint: give --init-from DIR (the released "
                              "qwbu/univla-7b folder) and --tokenizer PATH (LLaMA-2's tokenizer folder)")
        if self.shard_size is not None and (self.strategy != "hsdp" or self.shard_size < 1):
            raise ConfigError(f"--shard-size is the hsdp shard group, 1 or more, got {self.shard_size} with "
                              f"--strategy {self.strategy}")
        if self.overwrite and self.resume is not None:
            raise ConfigError("--overwrite starts a new run and --resume continues one: give one of them")

    def check_paths(self) -> None:
        """Refuse, before anything heavy is imported or loaded, paths that cannot be what they are given as."""
        for flag, value in (("--cache", self.cache), ("--root", self.root), ("--init-from", self.init_from)):
            if value is not None and not Path(value).is_dir():
                raise ConfigError(f"{flag} {value}: no such folder")
        if self.tokenizer is not None:
            _check_tokenizer_folder(Path(self.tokenizer))
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} is a file; give a folder")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


# What transformers reads a LLaMA tokenizer from: the fast tokenizer's JSON, or sentencepiece's model.
_TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model")


def _check_tokenizer_folder(path: Path) -> None:
    """Refuse, before anything is loaded, a --tokenizer that is not a local tokenizer folder."""
    if not path.is_dir():
        raise ConfigError(f"--tokenizer {path}: no such folder (a local LLaMA-2 tokenizer folder, holding "
                          f"{' or '.join(_TOKENIZER_FILES)})")  # fmt: skip
    if not any((path / name).is_file() for name in _TOKENIZER_FILES):
        raise ConfigError(f"--tokenizer {path} holds no {' or '.join(_TOKENIZER_FILES)}: not a tokenizer folder")
