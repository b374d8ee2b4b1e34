"""The training skeleton, the pretraining and post-training recipes on it, and their parts: state, checkpoints,
schedule, metrics, distributed setup, parallelism."""

from glad_train.train.checkpoint import (
    checkpoint_dir,
    load_checkpoint,
    prune_checkpoints,
    resolve_resume,
    save_checkpoint,
    verify_checkpoint,
)
from glad_train.train.distributed import DistEnv, init_distributed
from glad_train.train.metrics import MetricsLog, plot_loss_curve, read_metrics
from glad_train.train.parallel import Parallel
from glad_train.train.recipes import POSTTRAIN, PRETRAIN, posttrain, pretrain
from glad_train.train.schedule import LRSchedule
from glad_train.train.state import TrainState
from glad_train.train.trainer import DataParts, ModelParts, Recipe, RunResult, Trainer

__all__ = [
    "POSTTRAIN",
    "PRETRAIN",
    "DataParts",
    "DistEnv",
    "LRSchedule",
    "MetricsLog",
    "ModelParts",
    "Parallel",
    "Recipe",
    "RunResult",
    "TrainState",
    "Trainer",
    "checkpoint_dir",
    "init_distributed",
    "load_checkpoint",
    "plot_loss_curve",
    "posttrain",
    "pretrain",
    "prune_checkpoints",
    "read_metrics",
    "resolve_resume",
    "save_checkpoint",
    "verify_checkpoint",
]
