"""Metrics: JSON lines (always), TensorBoard events (``--report-to tensorboard``), the loss curve as a PNG.

TensorBoard and matplotlib are optional extras (``tensorboard``, ``plot``): asking for TensorBoard without it is
an error before training starts; without matplotlib the curve is skipped with a warning.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from glad_train.errors import ConfigError

__all__ = ["TENSORBOARD_DIR", "MetricsLog", "plot_loss_curve", "read_metrics", "tensorboard_writer"]

log = logging.getLogger("glad_train")

TENSORBOARD_DIR = "tensorboard"


def tensorboard_writer() -> type:
    """TensorBoard's ``SummaryWriter`` class; ``ConfigError`` naming the extra when the package is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:  # torch.utils.tensorboard is torch's; it imports the tensorboard package
        raise ConfigError("--report-to tensorboard needs the tensorboard package: pip install "
                          "'glad-featcache[tensorboard]'") from err
    return SummaryWriter


class MetricsLog:
    """Appends one JSON object per line (and with ``tensorboard``, each number as a scalar under ``split/name``);
    a resumed run first drops the records after its checkpoint's step, from both."""

    def __init__(self, path: str | Path, resume_step: int | None = None, tensorboard: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        kept = [r for r in read_metrics(self.path) if r["step"] <= resume_step] if resume_step is not None else []
        if kept or self.path.exists():  # a fresh run's file appears with its first record, not empty before it
            self.path.write_text("".join(json.dumps(r) + "\n" for r in kept))
        self.writer = None
        if tensorboard:
            # purge_step hides what an interrupted run logged after the checkpoint it is resumed from.
            purge = None if resume_step is None else resume_step + 1
            self.writer = tensorboard_writer()(str(self.path.parent / TENSORBOARD_DIR), purge_step=purge)

    def write(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for key, value in record.items():
                if key != "step" and isinstance(value, int | float):
                    self.writer.add_scalar(f"{record['split']}/{key}", value, record["step"])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _series(records: Sequence[dict[str, Any]], curves: Sequence[str]) -> dict[str, list[tuple[int, float]]]:
    """Each curve's (step, value) points; what a log axis cannot show (zero, negative, not finite) left out."""
    train = [r for r in records if r.get("split", "train") == "train"]
    val = [r for r in records if r.get("split") == "val"]
    series = {k: [(r["step"], r[k]) for r in train if k in r] for k in curves}
    series["val_loss"] = [(r["step"], r["loss"]) for r in val]
    series = {k: [(s, v) for s, v in points if v > 0 and math.isfinite(v)] for k, points in series.items()}
    return {k: v for k, v in series.items() if v}


def plot_loss_curve(records: Sequence[dict[str, Any]], path: str | Path, curves: Sequence[str] = ("loss",),
                    title: str = "GLaD pretraining") -> Path | None:
    """The training records' ``curves`` (the objective's loss terms) and the validation loss against the step, on a
    log-scaled y axis.

    ``None`` (and one warning) where matplotlib is not installed.
    """
    try:
        from matplotlib.figure import Figure
    except ImportError:
        log.warning("%s not drawn: matplotlib is not installed (pip install 'glad-featcache[plot]')", Path(path).name)
        return None
    figure = Figure(figsize=(9, 5.4), dpi=100, layout="constrained")  # no pyplot: no global state, no display
    axes = figure.add_subplot()
    for name, points in _series(records, curves).items():
        steps, values = zip(*points, strict=True)
        axes.plot(steps, values, label=name, marker="o" if name == "val_loss" else None,
                  linestyle="--" if name == "val_loss" else "-")
    axes.set_yscale("log")
    axes.set(title=title, xlabel="step", ylabel="loss")
    axes.grid(True, which="both", alpha=0.3)
    if axes.lines:
        axes.legend()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path
