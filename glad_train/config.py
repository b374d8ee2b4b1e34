"""What a pretraining run is made of: one frozen, typed record, checked once and saved inside every checkpoint.

``PretrainConfig``'s fields are the options, defined once: ``glad-train pretrain``'s command-line options are built
from them (``click_options``). A field's metadata holds its ``flag`` (``--name``, or ``--name/--no-name`` for a
switch), its ``help`` and any further ``click.option`` keywords; its type and choices come from its annotation
(``X | None`` as ``X``, a ``Literal`` as a choice) and its default is the field's. featcache's ``ExtractOptions``
(``featcache/options.py``) follows the same pattern.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

from featcache import choices_of, click_options, type_hints
from glad_train.errors import ConfigError

__all__ = ["IMAGE_AUG_DEFAULT", "OPTIM_PRESETS", "RESUME_CHECKED_FIELDS", "RESUME_SAFE_FIELDS", "OptimPreset",
           "PosttrainConfig", "PretrainConfig", "RunConfig", "click_options", "optim_preset"]

Preset = Literal["tiny", "univla-7b"]
OptimName = Literal["default", "paper", "univla-libero", "glad-libero"]
DistillLoss = Literal["mse", "cosine"]
Schedule = Literal["cosine", "constant", "step"]
ActionMode = Literal["latent", "bins"]
Precision = Literal["auto", "bf16", "fp32"]
Strategy = Literal["ddp", "fsdp", "hsdp"]
ReportTo = Literal["jsonl", "tensorboard"]
ImageAug = Literal["none", "univla"]
Gripper = Literal["auto", "raw", "open-is-one"]
TargetArray = Literal["features", "pi3_features"]  # the store's geometry-feature arrays (featcache.arrays)
Fusion = Literal["late", "early"]

# --image-aug's default by --preset: UniVLA trains the 7B with its augmentation; the toy student trains without.
IMAGE_AUG_DEFAULT: dict[str, str] = {"tiny": "none", "univla-7b": "univla"}


@dataclass(frozen=True)
class OptimPreset:
    """AdamW and its learning-rate schedule."""

    lr: float
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    schedule: Schedule = "cosine"
    min_lr_ratio: float = 0.1
    clip_grad: float = 1.0


# ("default" | "paper", model preset) → optimiser. "paper" is GLaD's pretraining learning rate; the rest of it
# (constant schedule, no weight decay, clip 1.0) follows OpenVLA/Prismatic's VLA training recipe.
OPTIM_PRESETS: dict[tuple[str, str], OptimPreset] = {
    ("default", "tiny"): OptimPreset(lr=1e-3, weight_decay=0.01, warmup_steps=5, schedule="cosine"),
    ("default", "univla-7b"): OptimPreset(lr=2e-5, warmup_steps=500, schedule="cosine"),
    ("paper", "tiny"): OptimPreset(lr=5e-7, warmup_steps=0, schedule="constant"),
    ("paper", "univla-7b"): OptimPreset(lr=5e-7, warmup_steps=0, schedule="constant"),
}
# Post-training on LIBERO: UniVLA's finetune_libero.py (AdamW 3.5e-4, weight decay 1e-3, x0.1 at 80 % of the
# steps), and the paper's learning rate for GLaD's second stage (3.5e-5), otherwise the same.
for _preset in ("tiny", "univla-7b"):
    OPTIM_PRESETS[("univla-libero", _preset)] = OptimPreset(lr=3.5e-4, weight_decay=1e-3, schedule="step")
    OPTIM_PRESETS[("glad-libero", _preset)] = OptimPreset(lr=3.5e-5, weight_decay=1e-3, schedule="step")


def optim_preset(name: str, model_preset: str) -> OptimPreset:
    try:
        return OPTIM_PRESETS[(name, model_preset)]
    except KeyError:
        names = sorted({n for n, _ in OPTIM_PRESETS})
        raise ConfigError(f"unknown --optim-preset {name!r}; choose from {', '.join(names)}") from None


def _option(default: Any, help: str, flag: str, **click_kwargs: Any) -> Any:
    """A field with its command-line option; ``default=MISSING`` makes the option required."""
    metadata = {"flag": flag, "help": help, "click": click_kwargs}
    return field(metadata=metadata) if default is MISSING else field(default=default, metadata=metadata)


@dataclass(frozen=True)
class RunConfig:
    """What every training run is made of (``PretrainConfig`` and the recipes' configs extend it). ``None`` fields
    take their value from the store, the model or the optimiser preset."""

    cache: str = _option(MISSING, "The feature store (featcache extract --out).", "--cache", metavar="STORE")
    root: str | None = _option(None, "The dataset (LeRobot or RLDS). Default: the root in the store's provenance.", "--root",
                               metavar="DIR")
    camera: str | None = _option(None, "Camera to train on. Default: the store's first camera.", "--camera")
    # the student
    preset: Preset = _option("tiny", "Student: tiny (UniVLA's layout at toy sizes, CPU) or univla-7b (UniVLA's "
                             "release, from --init-from).", "--preset")
    init_from: str | None = _option(None, "Start from this UniVLA checkpoint folder (Hugging Face layout: the "
                                    "released qwbu/univla-7b, or a glad-train checkpoint). Needed by univla-7b.",
                                    "--init-from", metavar="DIR")
    tokenizer: str | None = _option(None, "Local LLaMA-2 tokenizer folder, extended with <PAD> and <ACT_0>..<ACT_15> "
                                    "as UniVLA does. Needed by univla-7b; tiny's default: a byte tokenizer.",
                                    "--tokenizer", metavar="PATH")
    freeze_vision: bool = _option(False, "Keep the vision towers fixed.", "--freeze-vision")
    # the GLaD objective
    target_array: TargetArray = _option("features", "The store array of geometry targets: features (VGGT's) or "
                                        "pi3_features (featcache extract --teacher pi3).", "--target-array")
    fusion: Fusion = _option("late", "late: align the LLM's hidden states at the image tokens (GLaD); early: align "
                             "the fused DINOv2+SigLIP patch features (the projector's input) and add the aligned "
                             "features back to them, by a learned weight, before the projector (docs/training.md).",
                             "--fusion")
    distill_weight: float = _option(1.0, "λ in CE + λ·distill.", "--distill-weight")
    distill_loss: DistillLoss = _option("mse", "Distance between the aligned states and the teacher's features.",
                                        "--distill-loss")
    align_layer: int | None = _option(None, "Align hidden_states[K] at the image tokens: the output of LLaMA block K "
                                      "(the last block's is after the final norm). Default: the last.",
                                      "--align-layer", metavar="K")
    actions: ActionMode | None = _option(None, "latent: UniVLA's four <ACT_k> tokens per frame, codes from the "
                                         "store's latent actions (featcache extract --teacher univla-lam) or from "
                                         "--action-column; bins: OpenVLA's 256 bins of a continuous column. "
                                         "Default: latent where the store holds latent actions or --action-column "
                                         "is given, bins otherwise.", "--actions")
    action_column: str | None = _option(None, "Dataset column of the actions: four codes 0..15 per frame (latent), "
                                        "or a continuous vector (bins; default 'action').", "--action-column",
                                        metavar="COLUMN")
    # data
    val_episodes: float = _option(0.0, "Validation split: the last N episodes, or a fraction (< 1) of them.",
                                  "--val-episodes", metavar="N|FRACTION")
    image_aug: ImageAug | None = _option(None, "Training images: univla: UniVLA's augmentation (a random square crop "
                                         "of 90 % of the area, resized back, then colour jitter), the cached target "
                                         "resampled to the same crop; none: as they are. Default: univla for "
                                         "univla-7b, none for tiny.", "--image-aug")
    eval_crop: bool = _option(False, "Validate on the centre 90 % of each image (as UniVLA evaluates), the target "
                              "cropped to match.", "--eval-crop")
    num_workers: int = _option(0, "DataLoader workers (spawned).", "--num-workers")
    verify_checksums: bool = _option(True, "Check each store shard's sha256 against its record on first read.",
                                     "--verify-checksums/--no-verify-checksums")
    # optimisation
    optim_preset: OptimName = _option("default", "paper: GLaD's pretraining learning rate 5e-7, constant.",
                                      "--optim-preset")
    steps: int = _option(100, "Optimizer steps in all.", "--steps")
    batch_size: int = _option(8, "Samples per micro-batch, per process.", "--batch-size")
    grad_accum: int = _option(1, "Micro-batches per optimizer step.", "--grad-accum")
    lr: float | None = _option(None, "Peak learning rate (default: the optimiser preset's).", "--lr")
    weight_decay: float | None = _option(None, "AdamW weight decay (default: the preset's).", "--weight-decay")
    warmup_steps: int | None = _option(None, "Linear warm-up steps (default: the preset's).", "--warmup-steps")
    schedule: Schedule | None = _option(None, "After warm-up (default: the preset's).", "--schedule")
    clip_grad: float | None = _option(None, "Gradient-norm clip (default: the preset's, 1.0).", "--clip-grad")
    # bookkeeping
    out: str = _option("glad-output", "Checkpoints, metrics.jsonl and loss_curve.png. Must be empty or absent "
                       "unless --resume or --overwrite.", "--out", metavar="DIR")
    overwrite: bool = _option(False, "Start a new run in a used --out: its checkpoints, metrics and curve are "
                              "deleted first.", "--overwrite")
    checkpoint_every: int = _option(0, "Steps between checkpoints (0: only at the end).", "--checkpoint-every")
    keep_checkpoints: int = _option(0, "Keep only the newest N checkpoints (0: all).", "--keep-checkpoints",
                                    metavar="N")
    eval_every: int = _option(0, "Steps between validations (0: only at the end).", "--eval-every")
    log_every: int = _option(1, "Steps between metrics records.", "--log-every")
    report_to: ReportTo = _option("jsonl", "jsonl: metrics.jsonl; tensorboard: also TensorBoard events under "
                                  "OUT/tensorboard (the tensorboard extra).", "--report-to")
    resume: str | None = _option(None, "Continue from a checkpoint folder; alone: the newest under --out.",
                                 "--resume", is_flag=False, flag_value="latest", metavar="[CHECKPOINT]")
    stop_after: int | None = _option(None, "End this invocation after that many steps (resume later), as a "
                                     "time-limited job would.", "--stop-after")
    seed: int = _option(0, "Seed of the initialisation and of the data order.", "--seed")
    device: str = _option("auto", "auto, cpu, cuda or cuda:N.", "--device")
    precision: Precision = _option("auto", "auto: bf16 on CUDA (autocast; with FSDP also bf16 parameters, fp32 "
                                   "gradient reduction), fp32 on CPU.", "--precision")
    # several processes
    strategy: Strategy = _option("ddp", "ddp: a full replica per process; fsdp: parameters, gradients and AdamW state "
                                 "sharded over all processes (FSDP2, each vision and LLaMA block a unit); hsdp: "
                                 "sharded within --shard-size processes, replicated across the groups.", "--strategy")
    shard_size: int | None = _option(None, "hsdp: processes a model is sharded over (default: the processes of a "
                                     "node, torchrun's LOCAL_WORLD_SIZE).", "--shard-size", metavar="N")
    activation_checkpointing: bool = _option(False, "Recompute each LLaMA block's activations in the backward pass "
                                             "(non-reentrant) instead of keeping them.", "--activation-checkpointing")
    progress: bool | None = _option(None, "A progress bar (default: on a terminal).", "--progress/--no-progress")
    plot: bool = _option(True, "Draw loss_curve.png at the end (the plot extra: matplotlib).", "--plot/--no-plot")
    extra: dict[str, Any] = field(default_factory=dict, compare=False)  # free-form notes, saved with the run

    def __post_init__(self) -> None:
        if self.image_aug is None and self.preset in IMAGE_AUG_DEFAULT:
            # Resolved here, so that a checkpoint's config names the augmentation its run trained with.
            object.__setattr__(self, "image_aug", IMAGE_AUG_DEFAULT[self.preset])
        hints = type_hints(type(self))
        for f in fields(self):
            choices = choices_of(f, hints[f.name])
            value = getattr(self, f.name)
            if choices and value is not None and value not in choices:
                raise ConfigError(f"{f.metadata['flag']} must be one of {', '.join(choices)}, got {value!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            # NaN passes every comparison below: refuse it (and Inf) for every number, by its flag.
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{f.metadata.get('flag', f.name)} must be a finite number, got {value}")
        positive = {"steps": self.steps, "batch-size": self.batch_size, "grad-accum": self.grad_accum,
                    "log-every": self.log_every}
        for name, value in positive.items():
            if value < 1:
                raise ConfigError(f"--{name} must be >= 1, got {value}")
        non_negative = {"num-workers": self.num_workers, "checkpoint-every": self.checkpoint_every,
                        "keep-checkpoints": self.keep_checkpoints, "eval-every": self.eval_every,
                        "distill-weight": self.distill_weight, "val-episodes": self.val_episodes,
                        "warmup-steps": self.warmup_steps or 0, "weight-decay": self.weight_decay or 0}
        for name, value in non_negative.items():
            if value < 0:
                raise ConfigError(f"--{name} must be >= 0, got {value}")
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

    def action_mode(self, store_has_codes: bool) -> ActionMode:
        """``--actions``, its default resolved: latent (UniVLA's objective) with an ``--action-column`` or where the
        store holds latent-action codes; bins otherwise."""
        if self.actions is not None:
            return self.actions
        return "latent" if self.action_column is not None or store_has_codes else "bins"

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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


@dataclass(frozen=True)
class PretrainConfig(RunConfig):
    """A GLaD pretraining run (``glad-train pretrain``): the run's options as they are, on a store of Bridge or any
    dataset."""


@dataclass(frozen=True)
class PosttrainConfig(RunConfig):
    """GLaD's second stage (``glad-train posttrain``): UniVLA's LIBERO post-training (LoRA on the student, its action
    decoder and the alignment head trained in full) from a store holding the dataset's features and its latent
    actions of window ``window``."""

    optim_preset: OptimName = _option("univla-libero", "univla-libero: UniVLA's post-training (AdamW 3.5e-4, weight "
                                      "decay 1e-3, x0.1 at 80 % of the steps); glad-libero: the paper's 3.5e-5.",
                                      "--optim-preset")  # fmt: skip
    lora_rank: int = _option(32, "LoRA rank on the student (alpha: min(rank, 16), as UniVLA).", "--lora-rank")
    no_align: bool = _option(False, "UniVLA's recipe alone, without GLaD's alignment term (the ablation baseline).",
                             "--no-align")  # fmt: skip
    window: int = _option(12, "Actions per chunk; the store's latent actions must be of the same window "
                          "(featcache extract --teacher univla-lam --lam-window 12).", "--window")  # fmt: skip
    decoder_width: int = _option(512, "The action decoder's width (UniVLA: 512; a multiple of 64).", "--decoder-width")
    init_decoder: str | None = _option(None, "Start the action decoder from this action_decoder.pt.",
                                       "--init-decoder", metavar="FILE")  # fmt: skip
    save_every: int = _option(0, "Steps between exports (a checkpoint with the adapter, the merged model, the "
                              "decoder, the alignment head and the statistics; 0: only at the end).", "--save-every")
    gripper: Gripper = _option("auto", "The action column's gripper (dimension 6): raw, LIBERO's -1 open / +1 close, "
                               "made 1 = open as UniVLA does; open-is-one, already so (the IPEC LIBERO copies); "
                               "auto: raw where the column has negative values, else open-is-one.",
                               "--gripper")  # fmt: skip
    dataset_name: str | None = _option(None, "The key of dataset_statistics.json, which UniVLA's evaluation "
                                       "un-normalises with (libero_spatial, …). Default: the dataset folder's name.",
                                       "--dataset-name")  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, value in (("lora-rank", self.lora_rank), ("window", self.window)):
            if value < 1:
                raise ConfigError(f"--{name} must be >= 1, got {value}")
        if self.save_every < 0:
            raise ConfigError(f"--save-every must be >= 0, got {self.save_every}")
        if self.decoder_width < 64 or self.decoder_width % 64:
            raise ConfigError(f"--decoder-width must be a multiple of 64, got {self.decoder_width}")
        if self.actions == "bins":
            raise ConfigError("--actions bins: post-training predicts latent actions and decodes them to a chunk")
        if self.align_layer is not None:
            raise ConfigError("--align-layer: post-training aligns the last layer, the states its decoder reads")
        if self.fusion != "late":
            raise ConfigError("--fusion early changes the student's forward (the fusion before the projector), "
                              "which UniVLA's evaluation does not run: post-training fuses late")
        if self.freeze_vision:
            raise ConfigError("--freeze-vision: post-training trains LoRA on the towers as UniVLA does; the base "
                              "weights are frozen already")  # fmt: skip

    def check_paths(self) -> None:
        super().check_paths()
        if self.init_decoder is not None and not Path(self.init_decoder).is_file():
            raise ConfigError(f"--init-decoder {self.init_decoder}: no such file")


# Fields a resumed run may change: how long, where and how it reports and checks, how it is spread over processes
# (strategy, world size and activation checkpointing change the order of floating-point sums, not what is
# computed), --init-from (a resumed run's weights are its checkpoint's) and --eval-crop (the validation view, not
# what training computes); not what it computes (--image-aug among them).
RESUME_SAFE_FIELDS = frozenset(
    {"steps", "resume", "out", "overwrite", "num_workers", "checkpoint_every", "keep_checkpoints", "eval_every",
     "log_every", "report_to", "progress", "plot", "device", "verify_checksums", "stop_after", "strategy",
     "shard_size", "activation_checkpointing", "init_from", "eval_crop", "extra", "save_every", "init_decoder"}
)
# Fields a resumed run may change as long as what they stand for stays: --root may move (the store checks the
# dataset's fingerprint and content wherever it is, and the split must be the checkpoint's), --tokenizer may move (its
# content fingerprint must be the checkpoint's), --batch-size may change with the number of processes (their
# product, the global micro-batch, must be the checkpoint's).
RESUME_CHECKED_FIELDS = frozenset({"root", "tokenizer", "batch_size"})


# What transformers reads a LLaMA tokenizer from: the fast tokenizer's JSON, or sentencepiece's model.
_TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model")


def _check_tokenizer_folder(path: Path) -> None:
    """Refuse, before anything is loaded, a --tokenizer that is not a local tokenizer folder."""
    if not path.is_dir():
        raise ConfigError(f"--tokenizer {path}: no such folder (a local LLaMA-2 tokenizer folder, holding "
                          f"{' or '.join(_TOKENIZER_FILES)})")  # fmt: skip
    if not any((path / name).is_file() for name in _TOKENIZER_FILES):
        raise ConfigError(f"--tokenizer {path} holds no {' or '.join(_TOKENIZER_FILES)}: not a tokenizer folder")
