"""Stage 1, pipeline overhead: end-to-end ``featcache extract`` time over teacher-only compute time, same frames.

Side by side in one run, rounds alternating (ABBA):
* teacher only: ``teacher.encode`` (forward pass + pooling) over the frames, already decoded and preprocessed in
  memory, in batches of the same size as the extraction;
* ``featcache.runner.extract`` (in-process, ``workers=0``) over the same frames with the same teacher: decode,
  preprocess, forward, pool, float16, write and fsync the shards, records, publish.
Then the throughput ceiling of everything but the teacher: the same extraction with a no-op teacher that still
preprocesses, pools a VGGT-1B-sized token tensor and returns VGGT-1B-shaped targets (256 x 2048), so decode +
preprocess + pool + write are what is measured; and each of those parts alone.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _common import BENCH_DIR, CAMERA, Timed, bench_teacher_spec, best, interleaved, machine_header, sample_dataset, table, verdict  # noqa: E402

TARGET = 1.10


class NoopTeacher:
    """What extraction needs of a teacher, minus the network: preprocess, pool a token grid, return targets."""

    def __init__(self, spec) -> None:
        self.spec = spec
        self.feature_dim = spec.feature_dim

    def prepare(self, windows: np.ndarray) -> torch.Tensor:
        from featcache.teachers.vggt import preprocess_frames

        n, window = windows.shape[:2]
        return preprocess_frames(windows.reshape(n * window, *windows.shape[2:]))

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        from featcache.teachers.vggt import pool_patch_tokens

        n = len(images)
        patch = self.spec.config.patch_size
        rows, cols = images.shape[-2] // patch, images.shape[-1] // patch
        tokens = torch.zeros(n, rows * cols, self.feature_dim)
        return pool_patch_tokens(tokens, rows, cols, self.spec.target.grid)

    def targets(self, windows: np.ndarray) -> torch.Tensor:
        return self.encode(self.prepare(windows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--episode-length", type=int, default=64)
    parser.add_argument("--size", type=int, default=256, help="frame height and width (VGGT sees 518x518)")
    parser.add_argument("--teacher", default="bench", help="'bench' (bench/_common.py BENCH_TEACHER) or a preset")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--frames-per-shard", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    from featcache.runner import ExtractOptions, extract
    import featcache.runner.task as task
    from featcache.sources import SourceSpec, open_source
    from featcache.store import StoreLayout, create_store
    from featcache.teachers.registry import load_teacher, resolve_teacher
    from featcache.teachers.vggt import pool_patch_tokens, preprocess_frames

    machine_header("Stage 1: pipeline overhead (featcache extract vs teacher only)")
    root = sample_dataset(f"pipeline-{args.size}", [args.episode_length] * args.episodes, (args.size, args.size))
    source = SourceSpec(root=str(root))
    info = open_source(source).info
    frames = info.num_frames
    spec = bench_teacher_spec() if args.teacher == "bench" else resolve_teacher(args.teacher, random_init=True)
    teacher = load_teacher(spec, "cpu")  # what extract's in-process task gets (built once per process)

    # Teacher only: the same frames, decoded and preprocessed beforehand, in extraction-sized batches.
    src = open_source(source)
    decoded = np.concatenate([src.frames(CAMERA, e, 0, e.length) for e in info.episodes])
    images = preprocess_frames(decoded)[:, None]  # [N, 1, 3, 518, 518]
    out = BENCH_DIR / "stores" / "pipeline.zarr"
    out.parent.mkdir(parents=True, exist_ok=True)

    def teacher_only() -> None:
        for i in range(0, frames, args.batch_size):
            teacher.encode(images[i : i + args.batch_size]).numpy().astype(np.float16)

    def end_to_end() -> None:
        extract(source, spec, ExtractOptions(out=str(out), batch_size=args.batch_size,
                                             frames_per_shard=args.frames_per_shard, overwrite=True, progress=False))

    teacher_only()  # warm-up: first-call allocations and kernel selection
    seconds = interleaved({"teacher": teacher_only, "extract": end_to_end}, args.rounds)
    ratios = [e / t for e, t in zip(seconds["extract"], seconds["teacher"])]
    t_teacher, t_extract = best(seconds["teacher"]), best(seconds["extract"])

    # The fixed cost of a run (open the dataset and the store, plan, finish): a rerun with every shard done.
    with Timed() as t_fixed:
        extract(source, spec, ExtractOptions(out=str(out), batch_size=args.batch_size,
                                             frames_per_shard=args.frames_per_shard, progress=False))

    # The parts of everything else, each alone, on the same frames.
    with Timed() as t_decode:
        for e in info.episodes:
            src.frames(CAMERA, e, 0, e.length)
    with Timed() as t_pre:
        preprocess_frames(decoded)
    spec_1b = resolve_teacher("vggt-1b", random_init=True, grid=(16, 16))
    with Timed() as t_pool:
        for i in range(0, frames, args.batch_size):
            n = min(args.batch_size, frames - i)
            pool_patch_tokens(torch.zeros(n, 37 * 37, spec_1b.feature_dim), 37, 37, (16, 16)).numpy().astype(np.float16)
    rows = np.zeros((args.frames_per_shard, 256, spec_1b.feature_dim), dtype=np.float16)
    layout = StoreLayout(cameras=(CAMERA,), num_frames=frames, row_shape=(256, spec_1b.feature_dim),
                         frames_per_shard=args.frames_per_shard, array="features")
    write_path = BENCH_DIR / "stores" / "pipeline-write.zarr"
    shutil.rmtree(write_path, ignore_errors=True)
    from featcache.runner.run import wanted_provenance

    writer = create_store(write_path, wanted_provenance(info, spec_1b, layout), *info.frame_indices())
    with Timed() as t_write:
        for shard in range(layout.num_shards):
            start, stop = layout.shard_range(shard)
            writer.write_shard(CAMERA, shard, rows[: stop - start])
    shutil.rmtree(write_path, ignore_errors=True)

    # No-op teacher, VGGT-1B-shaped targets: the ceiling of everything else.
    task.load_teacher = lambda spec, device: NoopTeacher(spec)  # in-process (workers=0) tasks call this
    noop_out = BENCH_DIR / "stores" / "pipeline-noop.zarr"
    noop = []
    for _ in range(3):
        with Timed() as t:
            extract(source, spec_1b, ExtractOptions(out=str(noop_out), batch_size=args.batch_size,
                                                    frames_per_shard=args.frames_per_shard, overwrite=True,
                                                    progress=False))
        noop.append(t)
    task.load_teacher = load_teacher
    fastest = min(noop, key=lambda t: t.wall)
    shutil.rmtree(noop_out, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)

    per_frame_teacher = 1000 * t_teacher / frames
    overhead_ms = 1000 * (t_extract - t_teacher) / frames
    cfg = spec.config
    print(f"{frames} frames of {args.size}x{args.size} (VGGT input 518x518, 1374 tokens), teacher {args.teacher} "
          f"(VGGT architecture, {cfg.embed_dim}-d, ViT depth {cfg.patch_embed.depth} + {cfg.depth} frame/global pairs, "
          f"random weights, fp32, targets 256x{cfg.feature_dim}), batch {args.batch_size}, {args.frames_per_shard} frames per shard, "
          f"{args.rounds} rounds ABBA; best round of each\n")
    table(["measure", "seconds", "ms / frame", "frames/s"], [
        ["teacher only (encode: forward + pool)", t_teacher, per_frame_teacher, frames / t_teacher],
        ["featcache extract, end to end", t_extract, 1000 * t_extract / frames, frames / t_extract],
    ])
    with_pre = t_teacher + t_pre.wall
    table(["ratio", "value", "verdict"], [
        ["extract / teacher only (best rounds)", t_extract / t_teacher, verdict(t_extract / t_teacher, TARGET, False)],
        ["extract / (teacher + preprocess, i.e. teacher.targets)", t_extract / with_pre, ""],
        ["per round", ", ".join(f"{r:.3f}" for r in ratios), ""],
        ["projected for a 100 ms/frame teacher", 1 + overhead_ms / 100, verdict(1 + overhead_ms / 100, TARGET, False)],
        ["projected for a 50 ms/frame teacher", 1 + overhead_ms / 50, verdict(1 + overhead_ms / 50, TARGET, False)],
    ])
    print(f"overhead beyond the teacher: {overhead_ms:.1f} ms/frame (projection: 1 + overhead / teacher time), of "
          f"which the run's fixed cost (open dataset and store, plan, publish; a rerun with nothing to do took "
          f"{t_fixed.wall:.2f} s) is {1000 * t_fixed.wall / frames:.1f} ms/frame at {frames} frames\n")
    table(["everything else (no teacher), VGGT-1B-shaped targets 256x2048 f16", "ms / frame", "frames/s",
           "frames per CPU-second"], [
        ["extract with a no-op teacher (decode+preprocess+pool+write)", 1000 * fastest.wall / frames,
         frames / fastest.wall, frames / max(fastest.cpu, 1e-9)],
        ["  decode alone (PyAV, sequential per episode)", 1000 * t_decode.wall / frames, frames / t_decode.wall,
         frames / max(t_decode.cpu, 1e-9)],
        ["  preprocess alone (Pillow bicubic to 518, crop)", 1000 * t_pre.wall / frames, frames / t_pre.wall,
         frames / max(t_pre.cpu, 1e-9)],
        ["  pool alone (37x37 -> 16x16, 2048 ch, to float16)", 1000 * t_pool.wall / frames, frames / t_pool.wall,
         frames / max(t_pool.cpu, 1e-9)],
        ["  write alone (1 MiB/frame, shards fsynced + checksummed)", 1000 * t_write.wall / frames,
         frames / t_write.wall, frames / max(t_write.cpu, 1e-9)],
    ])
    print(f"no-op extraction: {frames / fastest.wall:.1f} frames/s on {torch.get_num_threads()} threads = "
          f"{frames / fastest.wall / torch.get_num_threads():.1f} frames/s per core; "
          f"{frames / max(fastest.cpu, 1e-9):.1f} frames per CPU-second")


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(stage 1 took {time.perf_counter() - started:.0f} s)")
