"""Stage 3, training reads: cached-target samples/s through glad_train's DataLoader against a raw floor.

* targets: glad_train's training path, batched by its ``EpochBatchSampler`` (random order) and ``make_loader``
  (``spawn`` workers, persistent, prefetch 4) with 1, 2 and 4 workers, the workers carrying frame indices and the
  training process reading each batch's targets with ``TargetReader`` (the store's direct row reads);
* the floor: the same number of bytes (one VGGT-1B row, 256 x 2048 float16 = 1 MiB, per sample) read with
  ``os.preadv`` at random row offsets of a flat file of the same size, by as many processes as the loader has
  workers;
* image + target: full ``GladDataset`` items (lerobot decode of the 256x256 frame, the student's view of it: the
  teacher's region resized to 224x224, UniVLA's prompt and action tokens) and each batch's targets.
The store (uncompressed, as ``featcache extract`` writes by default) and the flat file are both read from the page
cache here (24 GiB of RAM, files of a few hundred MiB, each read once before timing): this measures the read path's
CPU cost, not a disk.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import BENCH_DIR, CAMERA, interleaved, machine_header, median, sample_dataset, table, verdict  # noqa: E402

TARGET = 0.7
NP, D = 256, 2048  # VGGT-1B's targets at the 16x16 grid


class TargetsInWorkers:
    """The read path before: each item is ``store.targets(camera, [index])`` in a DataLoader worker, through the
    store's decoding path (whole shards decoded, as for a compressed store), and every 1 MiB row then travels to
    the training process through shared memory."""

    def __init__(self, cache: str, camera: str, frames: np.ndarray) -> None:
        self.cache, self.camera, self.frames = cache, camera, frames
        self._store = None

    def __len__(self) -> int:
        return len(self.frames)

    def __getstate__(self) -> dict:
        return self.__dict__ | {"_store": None}

    def __getitem__(self, i: int) -> dict:
        import torch

        from featcache.store import open_store

        if self._store is None:
            self._store = open_store(self.cache)
        self._store._direct = {self.camera: False}  # force the decoding path
        index = int(self.frames[i])
        return {"target": torch.from_numpy(self._store.targets(self.camera, [index])[0]), "index": index}


class IndicesOnly(TargetsInWorkers):
    """What glad_train's training loader now carries for the target: the frame index alone (the workers' image
    work is measured separately below)."""

    def __getitem__(self, i: int) -> dict:
        return {"index": int(self.frames[i])}


def collate_rows(items: list[dict]) -> dict:
    import torch

    batch = {"index": torch.tensor([it["index"] for it in items])}
    if "target" in items[0]:
        batch["targets"] = torch.stack([it["target"] for it in items])
    return batch


def _floor_worker(path: str, nbytes: int, batch: int, tasks, done) -> None:
    """A persistent process: for each list of offsets it is given, read ``nbytes`` at each one into fresh buffers,
    ``batch`` rows at a time (as a batch is collated), then report."""
    fd = os.open(path, os.O_RDONLY)
    try:
        while (offsets := tasks.get()) is not None:
            for b in range(0, len(offsets), batch):
                out = np.empty((min(batch, len(offsets) - b), nbytes), dtype=np.uint8)
                for k, offset in enumerate(offsets[b : b + batch]):
                    os.preadv(fd, [out[k]], offset)
            done.put(len(offsets))
    finally:
        os.close(fd)


def make_store(root: Path, path: Path) -> None:
    """A complete, published store for ``root`` with VGGT-1B-shaped random float16 rows."""
    from featcache.runner.run import wanted_provenance
    from featcache.sources import SourceSpec, open_source
    from featcache.store import StoreLayout, create_store
    from featcache.teachers.registry import resolve_teacher

    info = open_source(SourceSpec(root=str(root))).info
    spec = resolve_teacher("vggt-1b", random_init=True, grid=(16, 16))
    layout = StoreLayout(cameras=(CAMERA,), num_frames=info.num_frames, row_shape=(NP, D), array="features")
    shutil.rmtree(path, ignore_errors=True)
    writer = create_store(path, wanted_provenance(info, spec, layout), *info.frame_indices())
    rng = np.random.default_rng(0)
    for shard in range(layout.num_shards):
        start, stop = layout.shard_range(shard)
        writer.write_shard(CAMERA, shard, rng.standard_normal((stop - start, NP, D), dtype=np.float32))
    writer.publish()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", default="1,2,4")
    parser.add_argument("--image-items", type=int, default=160, help="items per epoch of the image + target loader")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--passes", type=int, default=2, help="epochs per timed run")
    args = parser.parse_args()

    import torch

    from glad_train.data import (BinnedActions, Collate, EpochBatchSampler, GladDataset, PairedSpec, StudentView,
                                 TargetReader, action_bounds, load_tokenizer, make_loader, open_paired, teacher_crop)

    machine_header("Stage 3: training reads (glad_train DataLoader vs raw random reads)")
    root = sample_dataset("reads-256", [args.episode_length] * args.episodes, (256, 256))
    cache = BENCH_DIR / "stores" / "reads.zarr"
    make_store(root, cache)
    paired = open_paired(str(cache), str(root))
    n = paired.info.num_frames
    row_bytes = NP * D * 2
    flat = BENCH_DIR / "stores" / "reads.flat"
    with open(flat, "wb") as f:
        rng = np.random.default_rng(1)
        for _ in range(n):
            f.write(rng.integers(0, 255, row_bytes, dtype=np.uint8).tobytes())
    # Both files once through the page cache before anything is timed.
    for path in [flat, *cache.rglob("*")]:
        if path.is_file():
            path.read_bytes()

    frames = np.arange(n, dtype=np.int64)
    ctx = mp.get_context("spawn")
    workers = [int(w) for w in args.workers.split(",")]
    samples = len(frames) // args.batch_size * args.batch_size
    reader = TargetReader(str(cache), CAMERA, array="features")
    assert reader.store._direct_layout(CAMERA)  # the direct path applies to this store
    rows = []
    for w in workers:
        sampler = EpochBatchSampler(len(frames), args.batch_size, seed=0)
        loaders = {
            "glad_train": make_loader(IndicesOnly(str(cache), CAMERA, frames), sampler, collate_rows, num_workers=w),
            "in_workers": make_loader(TargetsInWorkers(str(cache), CAMERA, frames), sampler, collate_rows,
                                      num_workers=w),
        }
        epoch = [0]

        def through(name: str):
            def run() -> None:
                for _ in range(args.passes):
                    sampler.set_position(epoch[0])
                    epoch[0] += 1
                    for batch in loaders[name]:
                        if name == "glad_train":
                            reader(batch)  # what the training loop does with each batch
            return run

        order = torch.randperm(n, generator=torch.Generator().manual_seed(123)).tolist()[:samples]
        offsets = [i * row_bytes for i in order]
        shares = [offsets[k::w] for k in range(w)]
        tasks, done = ctx.Queue(), ctx.Queue()
        readers = [ctx.Process(target=_floor_worker, args=(str(flat), row_bytes, args.batch_size, tasks, done))
                   for _ in range(w)]
        for p in readers:
            p.start()

        def floor() -> None:
            for share in shares:
                tasks.put(share * args.passes)
            for _ in shares:
                done.get()

        floor()  # warm-up: the reader processes are started and have read once
        for name in loaders:
            through(name)()  # warm-up: starts the persistent workers (imports, store opened in each)
        seconds = interleaved({"loader": through("glad_train"), "floor": floor, "before": through("in_workers")},
                              args.rounds)
        t = {k: median(v) for k, v in seconds.items()}
        samples_run = samples * args.passes
        rows.append([w, samples_run / t["loader"], samples_run / t["floor"], t["floor"] / t["loader"],
                     ", ".join(f"{f / d:.2f}" for d, f in zip(seconds["loader"], seconds["floor"], strict=True)),
                     verdict(t["floor"] / t["loader"], TARGET, True), samples_run / t["before"],
                     t["floor"] / t["before"]])
        for _ in readers:
            tasks.put(None)
        for p in readers:
            p.join()
        del loaders
    print(f"{n} frames, targets {NP}x{D} float16 ({row_bytes / 2**20:.0f} MiB per sample), batch {args.batch_size}, "
          f"random order, {samples} samples per epoch, {args.passes} epochs per timed run; median of {args.rounds} "
          "rounds. glad_train: the DataLoader's workers carry each sample's frame index and the training process "
          "reads the batch's targets (TargetReader: one preadv per row into the batch tensor); the floor: as many "
          "persistent processes as workers reading the same bytes at random offsets of a flat file; before: the "
          "earlier path, store.targets in each worker (whole shards decoded), rows sent through shared memory.\n")
    table(["workers", "glad_train targets samples/s", "raw floor samples/s", "fraction of floor", "per round",
           "verdict", "before: samples/s", "before: fraction"], rows)

    # Image + target, as the training loop reads them: GladDataset items from the workers, targets read here.
    tokenizer = load_tokenizer(None)  # the tiny preset's built-in byte tokenizer
    low, high = action_bounds(str(root))
    actions = BinnedActions("action", tokenizer.bins_start, low, high)
    view = StudentView(teacher_crop(*paired.frame_shape, paired.preprocessing))
    spec = PairedSpec(str(root), str(cache), CAMERA, view)
    subset = np.random.default_rng(2).permutation(n)[: args.image_items]
    glad = GladDataset(spec, subset, tokenizer, actions, with_targets=False)
    collate = Collate(tokenizer.pad_id)
    image_rows = []
    for w in workers:
        sampler = EpochBatchSampler(len(subset), args.batch_size, seed=0)
        loader = make_loader(glad, sampler, collate, num_workers=w)
        for epoch in range(2):  # epoch 0 warms the workers up
            sampler.set_position(epoch)
            began = time.perf_counter()
            count = sum(len(reader(batch)["targets"]) for batch in loader)
            elapsed = time.perf_counter() - began
        image_rows.append([w, count / elapsed, count / elapsed / min(w, os.cpu_count() or 1)])
        del loader
    print(f"image + target: GladDataset items from the workers (lerobot pyav decode of a 256x256 frame, crop + "
          f"resize to 224x224, tokens) and each batch's 1 MiB targets read by the training process, {len(subset)} "
          "random frames, second epoch timed\n")
    table(["workers", "image + target samples/s", "per busy core"], image_rows)
    flat.unlink(missing_ok=True)
    shutil.rmtree(cache, ignore_errors=True)


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(stage 3 took {time.perf_counter() - started:.0f} s)")
