"""Stage 4, storage: bytes per frame and write throughput of float16 targets uncompressed, zstd, blosc+shuffle.

Each compressor writes the same rows through ``StoreWriter.write_shard`` (Zarr v3 sharded array, one chunk per
frame, shards of 64 frames, each shard fsynced and checksummed before its completion record), rounds alternating.
Two contents:
* the benchmark teacher's real targets (VGGT architecture, random weights, 256 x 384) on sample frames;
* VGGT-1B-shaped rows (256 x 2048) drawn from a normal distribution: noise-like mantissas, as trained features
  have; the compressors can only gain on the exponent bytes. (Real VGGT-1B features need its weights, not here.)
Random single-row reads (``store.targets``) of each store are timed too, since training reads rows one at a time.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import BENCH_DIR, CAMERA, bench_teacher_spec, machine_header, median, sample_dataset, table  # noqa: E402

from featcache.arrays import COMPRESSORS  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=128)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--reads", type=int, default=256, help="random single-row reads per store")
    args = parser.parse_args()

    from featcache.runner.run import wanted_provenance
    from featcache.sources import SourceSpec, open_source
    from featcache.store import StoreLayout, create_store, open_store
    from featcache.teachers.registry import load_teacher, resolve_teacher

    machine_header("Stage 4: storage (float16 none / zstd / blosc+shuffle)")
    root = sample_dataset("storage-256", [args.frames // 2, args.frames - args.frames // 2], (256, 256))
    source = open_source(SourceSpec(root=str(root)))
    info = source.info
    spec = bench_teacher_spec()
    teacher = load_teacher(spec, "cpu")
    frames = np.concatenate([source.frames(CAMERA, e, 0, e.length) for e in info.episodes])
    real = np.concatenate([teacher.targets(frames[i : i + 8, None]).numpy() for i in range(0, len(frames), 8)])
    contents = {
        f"teacher targets 256x{spec.feature_dim}": (real.astype(np.float16), spec),
        "VGGT-1B-shaped normal 256x2048": (
            np.random.default_rng(0).standard_normal((len(frames), 256, 2048), dtype=np.float32).astype(np.float16),
            resolve_teacher("vggt-1b", random_init=True),
        ),
    }
    rows = []
    for content, (values, tspec) in contents.items():
        n, raw = len(values), values[0].nbytes
        written: dict[str, list[float]] = {c: [] for c in COMPRESSORS}
        sizes, reads = {}, {c: [] for c in COMPRESSORS}
        for r in range(args.rounds):
            for compressor in COMPRESSORS if r % 2 == 0 else COMPRESSORS[::-1]:
                path = BENCH_DIR / "stores" / f"storage-{compressor}.zarr"
                shutil.rmtree(path, ignore_errors=True)
                layout = StoreLayout(cameras=(CAMERA,), num_frames=n, row_shape=(256, values.shape[-1]),
                                     compressor=compressor, array="features")
                writer = create_store(path, wanted_provenance(info, tspec, layout), *info.frame_indices())
                began = time.perf_counter()
                for shard in range(layout.num_shards):
                    start, stop = layout.shard_range(shard)
                    writer.write_shard(CAMERA, shard, values[start:stop])
                written[compressor].append(time.perf_counter() - began)
                writer.publish()
                sizes[compressor] = sum(rec.nbytes for rec in writer.book.records(CAMERA).values())
                store = open_store(path)
                order = np.random.default_rng(r).integers(0, n, args.reads)
                began = time.perf_counter()
                for i in order:
                    got = store.targets(CAMERA, [int(i)])
                reads[compressor].append(time.perf_counter() - began)
                assert np.array_equal(got[0], values[int(order[-1])])
                shutil.rmtree(path, ignore_errors=True)
        base = median(written["none"])
        for compressor in COMPRESSORS:
            t = median(written[compressor])
            rows.append([content, compressor, sizes[compressor] / n / 1024, sizes[compressor] / (n * raw),
                         n / t, n * raw / t / 2**20, t / base, args.reads / median(reads[compressor])])
    print(f"{len(frames)} frames per store, 64 frames per shard, zstd level 3, blosc zstd level 3 + byte shuffle; "
          f"median of {args.rounds} rounds, alternating; write time over the uncompressed store's\n")
    table(["content", "compressor", "KiB / frame", "size / raw", "write frames/s", "write MiB/s (raw)",
           "write time / none", "random 1-row reads/s"], rows)


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(stage 4 took {time.perf_counter() - started:.0f} s)")
