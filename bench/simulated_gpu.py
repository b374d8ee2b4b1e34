"""Extraction against a simulated GPU teacher: is the card kept busy?

    python bench/simulated_gpu.py [--fps 60 120] [--episodes 4 8]

The teacher's network is replaced by a wait of 1000/fps ms per frame that releases the GIL, as a CUDA kernel does;
its input preparation and its VGGT-1B-shaped output ([256, 2048] per frame) are real, and so is everything else:
decoding, the float16 cast, the shard encoding, sha256, fsync, records, scheduling. Two preprocessings side by side:
``--preprocess cpu`` (VGGT's Pillow resize to 518x518 in the worker's threads) and ``--preprocess device`` (the
uint8 frames handed over as decoded; the device's resize and network are one call, so one wait stands for both).
``featcache extract`` runs with its default settings (in-process on a CPU machine, ``--threads-per-worker`` 3) and,
for the CPU preprocessing, with one task thread (the serial path). The rate is marginal: (frames of the large
dataset - frames of the small one) / (difference of their wall times), so start-up does not blur it; the simulated
GPU is busy for 1/fps of each frame, so rate / fps is the fraction of the time it is kept busy. Also: the CPU cost
per frame of each stage, measured alone in one thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import BENCH_DIR, CAMERA, machine_header, sample_dataset, table, verdict  # noqa: E402

TARGET = 0.9


class SimulatedTeacher:
    """VGGT-1B's input preparation (as ``PooledPatchTeacher.prepare``, on the CPU or left to the device) and output
    shape; the device step (with ``device``: the resize too) is a GIL-free wait of ``seconds_per_frame``."""

    def __init__(self, spec, seconds_per_frame: float, preprocess: str = "cpu") -> None:
        from featcache.teachers.vggt.preprocess import resize_frames

        self.spec, self.seconds_per_frame = spec, seconds_per_frame
        self.feature_dim = spec.feature_dim
        self._preprocess = resize_frames if preprocess == "cpu" else None

    def prepare(self, windows: np.ndarray) -> torch.Tensor:
        if self._preprocess is None:
            return torch.from_numpy(np.ascontiguousarray(windows))
        n, window = windows.shape[:2]
        images = self._preprocess(windows.reshape(n * window, *windows.shape[2:]))
        return images.reshape(n, window, *images.shape[1:])

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        time.sleep(self.seconds_per_frame * len(images))
        return torch.zeros(len(images), self.spec.num_patches, self.feature_dim)

    def targets(self, windows: np.ndarray) -> torch.Tensor:
        return self.encode(self.prepare(windows))


def run_extract(root: Path, spec, out: Path, threads: int | None) -> float:
    from featcache.runner import ExtractOptions, extract

    options = {"threads_per_worker": threads} if threads else {}
    began = time.perf_counter()
    extract_summary = extract(
        __import__("featcache.sources", fromlist=["SourceSpec"]).SourceSpec(root=str(root)), spec,
        ExtractOptions(out=str(out), overwrite=True, progress=False, **options),
    )  # fmt: skip
    assert extract_summary.published
    return time.perf_counter() - began


def stage_costs(root: Path, spec, frames: int = 64) -> dict[str, float]:
    """CPU milliseconds per frame of each stage, alone, in this thread."""
    from featcache.options import ExtractOptions
    from featcache.runner.run import store_layout, wanted_provenance
    from featcache.sources import SourceSpec, open_source
    from featcache.store import create_store
    from featcache.teachers.common.frames import frame_windows

    source = open_source(SourceSpec(root=str(root)))
    teacher = SimulatedTeacher(spec, 0.0)
    costs = {}

    def cpu_ms(step) -> float:
        began = time.thread_time()
        result = step()
        costs_value = (time.thread_time() - began) * 1e3 / frames
        return result, costs_value

    windows, costs["decode (PyAV)"] = cpu_ms(lambda: frame_windows(source, CAMERA, 0, frames, 1))
    prepared, costs["prepare (Pillow 518x518)"] = cpu_ms(lambda: teacher.prepare(windows))
    encoded = teacher.encode(prepared)
    _, costs["float16 cast + finite check (on the device in extract; here on the CPU)"] = cpu_ms(
        lambda: torch.isfinite(encoded.to(torch.float16)).all()
    )
    info = source.info
    layout = store_layout(info, spec, ExtractOptions(out="x", frames_per_shard=frames))
    out = BENCH_DIR / "stores" / "stage-costs.zarr"
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    writer = create_store(out, wanted_provenance(info, spec, layout), *info.frame_indices())
    rows = encoded.numpy().astype(np.float16)
    _, costs["encode + write + fsync + sha256 + record"] = cpu_ms(lambda: writer.write_shard(CAMERA, 0, rows))
    return costs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fps", type=float, nargs="+", default=[60.0, 120.0], help="simulated teacher speeds")
    parser.add_argument("--episodes", type=int, nargs=2, default=[4, 8], help="small and large dataset (64 frames each)")
    args = parser.parse_args()

    import featcache.runner.task as task
    from featcache.teachers.registry import resolve_teacher

    machine_header("Extraction against a simulated GPU teacher (VGGT-1B-shaped output)")
    spec = resolve_teacher("vggt-1b", random_init=True)  # the spec only: no model is built
    small, large = (sample_dataset(f"simgpu-{n}", [64] * n) for n in args.episodes)
    frames = 64 * (args.episodes[1] - args.episodes[0])
    rows = []
    runs = (("cpu", "default (3 task threads)", None), ("cpu", "serial (1 task thread)", 1),
            ("device", "default (3 task threads)", None))  # fmt: skip
    for fps in args.fps:
        for preprocess, label, threads in runs:
            teacher = SimulatedTeacher(spec, 1.0 / fps, preprocess)
            task.load_teacher = lambda spec, device, teacher=teacher: teacher  # what every task of this process gets
            seconds = {root: run_extract(root, spec, BENCH_DIR / "stores" / "simgpu.zarr", threads)
                       for root in (small, large)}  # fmt: skip
            rate = frames / (seconds[large] - seconds[small])
            rows.append([f"{fps:g}", preprocess, label, rate, rate / fps,
                         verdict(rate / fps, TARGET, True) if threads is None else ""])  # fmt: skip
    table(["teacher frames/s", "preprocess", "extract", "marginal frames/s", "GPU-busy fraction", ""], rows)
    costs = stage_costs(small, spec)
    table(["stage", "CPU ms per frame"], [[k, v] for k, v in costs.items()] + [["all", sum(costs.values())]])
    total = sum(costs.values())
    print(f"At 120 frames/s the teacher takes 8.3 ms per frame; the CPU stages take {total:.1f} ms per frame, so "
          f"keeping up needs about {total / 8.33:.1f} cores busy beside the GPU (more for headroom).")


if __name__ == "__main__":
    main()
