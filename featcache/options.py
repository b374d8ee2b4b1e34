"""The extraction options, defined once: ``ExtractOptions`` and its companions (``TeacherOptions``, the teachers')
are the Python API, and the ``featcache extract`` options and the job spec's sections are built from their fields
(name, default, help; ``featcache.option_fields`` says how a field is declared, ``featcache.cli_options`` builds
the command-line options).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from featcache.arrays import COMPRESSORS
from featcache.encodings import ENCODINGS, OWN_DTYPE
from featcache.errors import BadInputError
from featcache.option_fields import Options as _Options
from featcache.option_fields import option as _option
from featcache.sources.registry import dataset_preset, dataset_presets, resolve_source
from featcache.store.layout import StoreLayout
from featcache.store.records import VERIFY_LEVELS
from featcache.teachers.kinds import teacher_kind
from featcache.teachers.options import TeacherOptions, parse_grid

__all__ = [
    "DEFAULT_WORKER_FAILURES",
    "ON_ERROR",
    "TARGET_DTYPES",
    "VERIFY_LEVELS",
    "ExtractOptions",
    "SourceOptions",
    "TeacherOptions",
    "VerifyOptions",
    "parse_grid",
]

ON_ERROR = ("fail", "skip-episode")
TARGET_DTYPES = (OWN_DTYPE, *ENCODINGS)
DEFAULT_WORKER_FAILURES = 3
# Sane bounds of the counts a run takes: past them a value is a typo or an attack (a shard of 2**63 frames is a
# store no run can fill), refused before anything is created.
MAX_FRAMES_PER_SHARD = 1 << 16
MAX_BATCH_SIZE = 4096
MAX_WORKERS = 1024
MAX_THREADS_PER_WORKER = 256
MAX_IN_FLIGHT = 1 << 16
MAX_WORKER_FAILURES = 1000
_LAYOUT_DEFAULTS = {f.name: f.default for f in fields(StoreLayout)}


def _dataset_help() -> str:
    """``--dataset``'s help, naming every preset of ``featcache/datasets.toml``."""
    presets = dataset_presets().values()
    found = ", ".join(p.name for p in presets if p.format != "rlds")
    on_disk = ", ".join(p.name for p in presets if p.format == "rlds")
    return f"A preset from `featcache datasets`: {found}; an RLDS folder given with --rlds DIR: {on_disk}."


@dataclass(frozen=True)
class SourceOptions(_Options):
    dataset: str | None = _option(None, _dataset_help(), "--dataset", "source")
    root: str | None = _option(None, "A local dataset folder: LeRobot (v2.0, v2.1 or v3.0), or RLDS as --rlds.",
                               "--root", "source", path=True)  # fmt: skip
    rlds: str | None = _option(None, "A local RLDS folder as TFDS writes it (dataset_info.json beside "
                               "NAME-train.tfrecord-* shards), read without TensorFlow.", "--rlds", "source",
                               path=True)  # fmt: skip
    repo_id: str | None = _option(None, "A LeRobot dataset on the Hugging Face hub (v2.0, v2.1 or v3.0).",
                                  "--repo-id", "source")  # fmt: skip
    revision: str | None = _option(None, "Hub revision (branch, tag or commit).", "--revision", "source")
    cameras: tuple[str, ...] = _option((), "Camera feature key; repeat for several.", "--camera", "source", multiple=True)

    def resolve(self):
        return resolve_source(self.dataset, self.root, self.repo_id, tuple(self.cameras), self.revision, self.rlds)

    def teacher_defaults(self, teacher: TeacherOptions) -> TeacherOptions:
        """``teacher`` with what the dataset preset sets where it is not given: the latent-action window UniVLA
        uses for that data."""
        kind = teacher_kind(teacher.name)
        takes = kind is not None and "lam_window" in kind.options and teacher.name in kind.presets
        if self.dataset is None or teacher.lam_window is not None or not takes:
            return teacher
        window = dataset_preset(self.dataset).lam_window
        return teacher if window is None else replace(teacher, lam_window=window)


@dataclass(frozen=True)
class ExtractOptions(_Options):
    out: str = _option("", "The store to create or resume (a .zarr folder).", "--out", "store", key="path", path=True,
                       required=True)  # fmt: skip
    frames_per_shard: int = _option(_LAYOUT_DEFAULTS["frames_per_shard"], "Frames per shard (the write unit).",
                                    "--frames-per-shard", "store", bounds=(1, MAX_FRAMES_PER_SHARD))  # fmt: skip
    compressor: str = _option(_LAYOUT_DEFAULTS["compressor"], "Codec of the array extracted (none, zstd, blosc).",
                              "--compressor", "store", choices=COMPRESSORS)  # fmt: skip
    target_dtype: str = _option(
        OWN_DTYPE,
        "How the teacher's features are stored: float16, or int8 (half the bytes: a fixed per-channel mean removed, "
        "a fixed randomized Hadamard rotation, int8 codes with one float16 scale per token; docs/store-format.md).",
        "--target-dtype", "store", choices=TARGET_DTYPES,
    )  # fmt: skip
    batch_size: int = _option(8, "Windows per teacher forward pass.", "--batch-size", "cluster",
                              bounds=(1, MAX_BATCH_SIZE))  # fmt: skip
    workers: int | None = _option(
        None,
        "Worker processes of a local dask cluster; 0 runs in-process. Default: one per GPU with --device cuda, "
        "in-process on the CPU.",
        "--workers", "cluster", bounds=(0, MAX_WORKERS),
    )  # fmt: skip
    threads_per_worker: int = _option(
        3,
        "Shards each worker (or the in-process run) works on at once: while one runs the teacher, the others decode, "
        "prepare and write.",
        "--threads-per-worker", "cluster", bounds=(1, MAX_THREADS_PER_WORKER),
    )  # fmt: skip
    scheduler: str | None = _option(None, "Join an existing dask cluster: tcp://HOST:PORT.", "--scheduler", "cluster")
    device: str = _option("cpu", "cpu, cuda or cuda:N.", "--device", "cluster")
    max_in_flight: int | None = _option(None, "Tasks in flight at once (default: two per task thread).", None, "cluster",
                                        bounds=(1, MAX_IN_FLIGHT))  # fmt: skip
    worker_failures: int | None = _option(
        None,
        f"Times a task may lose its worker before the run gives up on it (default {DEFAULT_WORKER_FAILURES}). On an "
        "existing cluster (scheduler) that is the scheduler's own setting (distributed.scheduler.allowed-failures): "
        "a value here that differs from it is refused.",
        None, "cluster", bounds=(0, MAX_WORKER_FAILURES),
    )  # fmt: skip
    on_error: str = _option(
        "fail", "fail: stop at the first bad episode; skip-episode: quarantine it (recorded in the store) and go on.",
        "--on-error", "errors", choices=ON_ERROR,
    )  # fmt: skip
    overwrite: bool = _option(
        False,
        "Replace an array made with other settings, or from episodes that changed (built beside the store, then "
        "swapped in); an array made with these settings is resumed instead.",
        "--overwrite", is_flag=True,
    )  # fmt: skip
    rebuild_identical: bool = _option(False, "With overwrite, rebuild an array made with these very settings too "
                                      "(featcache run --rebuild).")  # fmt: skip
    summary_path: str | None = _option(None, "Also write the JSON summary here.", "--summary")
    progress: bool | None = _option(None, "A progress bar (default: on a terminal; log lines otherwise).")
    publish: bool = _option(True, "Publish the store for readers once it is complete.")

    def __post_init__(self) -> None:
        self.check_bounds()
        checks = [
            (self.device in ("cpu", "cuda") or self.device.startswith("cuda:"),
             f"--device must be cpu, cuda or cuda:N, got {self.device!r}"),
            (self.on_error in ON_ERROR, f"--on-error must be one of {', '.join(ON_ERROR)}, got {self.on_error!r}"),
            (self.compressor in COMPRESSORS,
             f"--compressor must be one of {', '.join(COMPRESSORS)}, got {self.compressor!r}"),
            (self.target_dtype in (OWN_DTYPE, *ENCODINGS),
             f"--target-dtype must be one of {', '.join((OWN_DTYPE, *ENCODINGS))}, got {self.target_dtype!r}"),
            (bool(self.out), "--out is required: the store to create or resume"),
        ]  # fmt: skip
        for ok, message in checks:
            if not ok:
                raise BadInputError(message)


@dataclass(frozen=True)
class VerifyOptions(_Options):
    level: str = _option(
        "checksums",
        "none; checksums (every shard not yet verified: bytes against its record, no NaN/Inf); recompute (also "
        "`recompute` random frames of those shards recomputed with the teacher)",
        None, "verify", choices=VERIFY_LEVELS,
    )  # fmt: skip
    recompute: int = _option(4, "Frames recomputed at level recompute.", None, "verify")

    def __post_init__(self) -> None:
        if self.level not in VERIFY_LEVELS:
            raise BadInputError(f"verify.level must be one of {', '.join(VERIFY_LEVELS)}, got {self.level!r}")
        if self.level == "recompute" and (isinstance(self.recompute, bool) or not isinstance(self.recompute, int)
                                          or self.recompute < 1):  # fmt: skip
            raise BadInputError(f"verify.recompute must be a whole number >= 1 at level recompute, got {self.recompute!r}")

    @property
    def recompute_frames(self) -> int:
        """Frames to recompute: ``recompute`` at level recompute, none below it."""
        return self.recompute if self.level == "recompute" else 0
