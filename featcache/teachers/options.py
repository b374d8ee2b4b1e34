"""The teacher options (``TeacherOptions``): the Python API's, and those of ``featcache extract`` and of a job spec's
``teacher`` section, built from these fields. Which of them a teacher takes is its kind's
(``featcache.teachers.base.TeacherKind.options``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import click

from featcache.errors import BadInputError
from featcache.option_fields import Options, option
from featcache.teachers.common.settings import PRECISIONS
from featcache.teachers.kinds import TEACHER_KINDS

__all__ = ["Grid", "TeacherOptions", "parse_grid"]

MAX_GRID = 1024  # rows or columns of the student's patch grid
MAX_SEED = 2**63 - 1  # a seed is recorded as a signed 64-bit integer
MAX_WINDOW = 1024  # frames
MAX_LAYER = 1024


def parse_grid(value: str | tuple[int, int] | list[int]) -> tuple[int, int]:
    """``"16x16"``, ``"16"`` or ``[16, 16]`` → ``(16, 16)``."""
    try:
        parts = [int(p) for p in value.lower().split("x")] if isinstance(value, str) else [int(v) for v in value]
    except (ValueError, TypeError):
        parts = []
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or min(parts) < 1:
        raise BadInputError(f"--grid {value!r}: expected ROWSxCOLS or N, e.g. 16x16")
    if max(parts) > MAX_GRID:
        raise BadInputError(f"--grid {value!r}: at most {MAX_GRID} rows and columns")
    return parts[0], parts[1]


class Grid(click.ParamType):
    name = "ROWSxCOLS"

    def convert(self, value: Any, param: Any, ctx: Any) -> tuple[int, int]:
        try:
            return parse_grid(value)
        except BadInputError as err:
            self.fail(str(err), param, ctx)

    def unparse(self, value: tuple[int, int]) -> str:
        return "x".join(str(v) for v in value)


def _teacher_help() -> str:
    kinds = [kind.help.format(presets=", ".join(kind.presets)) for kind in TEACHER_KINDS.values()]
    return (f"Teacher preset: {', '.join(kinds[:-1])}, or {kinds[-1]}. Each fills its own array of the store; the tiny "
            "ones are for demos and tests, with --random-init.")  # fmt: skip


def _weights_help() -> str:
    hints = [f"{kind.name}, {kind.weights_hint}" for kind in TEACHER_KINDS.values()]
    return f"The teacher's checkpoint: for {'; for '.join(hints)}."


@dataclass(frozen=True)
class TeacherOptions(Options):
    name: str = option("vggt-1b", _teacher_help(), "--teacher", "teacher")
    config: str | None = option(None, "A config JSON of the teacher's kind (any size).", "--teacher-config", "teacher",
                                path=True)  # fmt: skip
    weights: str | None = option(None, _weights_help(), "--teacher-weights", "teacher")
    random_init: bool = option(False, "Random weights (demos only; recorded as not a real teacher).", "--random-init",
                               "teacher", is_flag=True)  # fmt: skip
    seed: int = option(0, "Seed of --random-init.", "--seed", "teacher", bounds=(0, MAX_SEED))
    grid: tuple[int, int] = option((16, 16), "Student patch grid the features are pooled to.", "--grid", "teacher",
                                   type=Grid())  # fmt: skip
    layer: int = option(-1, "Aggregator layer (-1 = last).", "--layer", "teacher", bounds=(-MAX_LAYER, MAX_LAYER))
    window: int = option(1, "Frames per window, ending at the target frame.", "--window", "teacher",
                         bounds=(1, MAX_WINDOW))  # fmt: skip
    precision: str | None = option(
        None,
        "fp32, bf16-autocast or bf16 (bf16 weights). Default: fp32 on the CPU, bf16-autocast on CUDA (docs/teacher.md "
        "gives each one's error).",
        "--precision", "teacher", choices=PRECISIONS,
    )  # fmt: skip
    compile: bool = option(False, "torch.compile the teacher's blocks (faster after a slow first batch).",
                           "--compile", "teacher", is_flag=True)  # fmt: skip
    preprocess: str = option(
        "cpu",
        "Where frames are resized: cpu (Pillow, in the worker's threads) or device (uint8 frames sent to the "
        "teacher's device and resized there by featcache.resample, equal to Pillow value for value, so the store is "
        "the same either way).",
        "--preprocess", "teacher", choices=("cpu", "device"),
    )  # fmt: skip
    lam_window: int | None = option(
        None,
        "univla-lam: frame t is paired with frame t + window - 1 (the episode's last, near its end). Default: the "
        "--dataset preset's window (12 for LIBERO, UniVLA's post-training), else 10, UniVLA's pretraining window; it "
        "uses 3 for low-frequency datasets, 15 for high-frequency ones.",
        "--lam-window", "teacher", bounds=(1, MAX_WINDOW),
    )  # fmt: skip

    def __post_init__(self) -> None:
        self.check_bounds()
        object.__setattr__(self, "grid", parse_grid(self.grid))
