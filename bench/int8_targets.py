"""int8 target arrays (issue 25): error, bytes, throughput and the effect on training, against float16.

1. Error per token row of VGGT-1B-shaped rows ``[256, 2048]``, Gaussian and with massive channels (a few fixed
   channels at 10–100× the rest, nearly constant across inputs, as reported for DINOv2), and of the random-weight
   tiny teacher's real rows ``[256, 128]``: float16, plain per-token absmax int8, and featcache's rotated int8.
2. Bytes per frame and write / read throughput of real stores (no compression and zstd), float16 against int8,
   through the store's writer (encoding included) and ``targets()`` (decoding included), rounds alternating.
3. The distillation loss and its gradient with int8 against float16 targets on the same batches: the loss change
   against the batch-to-batch spread of the loss, and the gradients' cosine.
4. Two short glad-train runs side by side on the same store in float16 and converted to int8 (one plot).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
from _common import BENCH_DIR, interleaved, machine_header, median, quiet_fd2, table  # noqa: E402

MASSIVE = ((3, 100.0), (700, 40.0), (1500, 10.0))  # channel, size against the others' unit spread


def vggt_rows(rng: np.random.Generator, frames: int, massive: bool) -> np.ndarray:
    rows = rng.normal(size=(frames, 256, 2048)).astype(np.float32)
    if massive:
        for channel, size in MASSIVE:
            rows[..., channel] = size * (1 + 0.05 * rng.normal(size=(frames, 256)))
    return rows


def errors(name: str, rows: np.ndarray, fitted_on: np.ndarray) -> list[list[object]]:
    from featcache.quantise import ROTATION_SEED, Int8Quantiser, per_token_dequantise, per_token_int8

    quantiser = Int8Quantiser.fit(fitted_on, ROTATION_SEED)
    ways = {
        "float16": rows.astype(np.float16).astype(np.float32),
        "int8 per token": per_token_dequantise(*per_token_int8(rows)),
        "int8 rotated (featcache)": quantiser.decode(quantiser.encode(rows)).astype(np.float32),
    }
    outliers = [c for c, _ in MASSIVE if c < rows.shape[-1]] if name.endswith("massive") else []
    ordinary = np.setdiff1d(np.arange(rows.shape[-1]), outliers)
    out = []
    for way, approx in ways.items():
        relative = (np.linalg.norm(approx - rows, axis=-1) / np.linalg.norm(rows, axis=-1)).ravel()
        cosine = (approx * rows).sum(-1) / (np.linalg.norm(approx, axis=-1) * np.linalg.norm(rows, axis=-1))
        on_ordinary = np.linalg.norm((approx - rows)[..., ordinary]) / np.linalg.norm(rows[..., ordinary])
        on_outliers = (np.linalg.norm((approx - rows)[..., outliers]) / np.linalg.norm(rows[..., outliers])
                       if outliers else float("nan"))  # fmt: skip
        out.append([name, way, f"{relative.mean():.3%}", f"{np.percentile(relative, 99):.3%}", f"{relative.max():.3%}",
                    f"{(1 - cosine).mean():.2e}", f"{on_ordinary:.3%}",
                    "—" if not outliers else f"{on_outliers:.3%}"])  # fmt: skip
    return out


def tiny_teacher_rows(frames: int) -> np.ndarray:
    from featcache.sample import write_sample_dataset
    from featcache.sources import SourceSpec, open_source
    from featcache.teachers.registry import resolve_teacher

    root = BENCH_DIR / "data" / "int8-teacher-rows"
    if not root.is_dir():
        with quiet_fd2():
            write_sample_dataset(root, lengths=[frames // 2, frames - frames // 2], image_size=(256, 256), seed=0)
    source = open_source(SourceSpec(root=str(root)))
    spec = resolve_teacher("vggt-tiny", random_init=True, grid=(16, 16))
    teacher = spec.build("cpu")
    camera = source.info.cameras[0]
    inputs = spec.decode(source, camera, 0, source.info.num_frames)
    return spec.compute(teacher, inputs, 8, np.arange(source.info.num_frames), camera).astype(np.float32)


def stores(rows: np.ndarray, folder: Path) -> dict[str, Path]:
    """One store per (dtype, compressor) holding ``rows`` for one camera, written through the store's writer."""
    from featcache.store import StoreLayout, create_store
    from tests.store.test_store import provenance

    paths = {}
    for dtype in ("float16", "int8"):
        for compressor in ("none", "zstd"):
            path = folder / f"{dtype}-{compressor}.zarr"
            shutil.rmtree(path, ignore_errors=True)
            layout = StoreLayout(cameras=("cam",), num_frames=len(rows), row_shape=rows.shape[1:], frames_per_shard=16,
                                 dtype=dtype, compressor=compressor, array="features")  # fmt: skip
            create_store(path, provenance(layout), np.zeros(len(rows), np.int64), np.arange(len(rows)))
            paths[f"{dtype}, {compressor}"] = path
    return paths


def write_all(path: Path, rows: np.ndarray) -> None:
    from featcache.store import StoreWriter

    writer = StoreWriter(path, array="features")
    for shard in range(writer.layout.num_shards):
        start, stop = writer.layout.shard_range(shard)
        writer.write_shard("cam", shard, writer.encode("cam", rows[start:stop].astype(np.float16)))


def throughput(rows: np.ndarray, rounds: int) -> list[list[object]]:
    from featcache.store import StoreLock, StoreWriter, open_store

    folder = BENCH_DIR / "int8-stores"
    folder.mkdir(parents=True, exist_ok=True)
    paths = stores(rows, folder)
    frames = len(rows)

    def writer_of(path: Path):
        def run() -> None:
            for record in (path / "cam" / "features" / "_records").glob("*.json"):
                record.unlink()  # each round writes every shard anew (the quantiser stays fixed)
            with StoreLock(path):
                write_all(path, rows)

        return run

    writes = interleaved({name: writer_of(path) for name, path in paths.items()}, rounds)
    for path in paths.values():
        StoreWriter(path, array="features").publish()  # readers are served published rows

    def reader_of(path: Path, encoded: bool = False):
        order = np.random.default_rng(0).permutation(frames)

        def run() -> None:  # a fresh reader each round: every shard verified against its record on first read
            reader = open_store(path)
            for start in range(0, frames, 8):
                reader.targets("cam", order[start:start + 8], encoded=encoded)

        return run

    reads = interleaved({name: reader_of(path) for name, path in paths.items()}, rounds)
    reads |= interleaved({"int8, none, as stored": reader_of(paths["int8, none"], encoded=True)}, rounds)
    table_rows = []
    for name in reads:
        path = paths[name.removesuffix(", as stored")]
        nbytes = sum(p.stat().st_size for p in (path / "cam" / "features" / "c").rglob("*") if p.is_file())
        write = writes.get(name)
        table_rows.append([name, f"{nbytes / frames:,.0f}", f"{nbytes / frames / 2**20:.4f}",
                           frames / median(write) if write else "—", frames / median(reads[name]),
                           median(writes["float16, none"]) / median(write) if write else "—",
                           median(reads["float16, none"]) / median(reads[name])])  # fmt: skip
    return table_rows


def loss_effect(batches: int, batch_size: int) -> list[list[object]]:
    """MSE distillation loss of a fixed random prediction against targets of ``batches`` batches, float16 and
    int8; the gradient with respect to the prediction (what flows into the alignment head)."""
    import torch

    from featcache.quantise import ROTATION_SEED, Int8Quantiser

    rng = np.random.default_rng(3)
    first = vggt_rows(rng, batch_size, massive=True)
    quantiser = Int8Quantiser.fit(first, ROTATION_SEED)
    losses, changes, cosines = [], [], []
    for batch in range(batches):
        exact = first if batch == 0 else vggt_rows(rng, batch_size, massive=True)
        half = torch.from_numpy(exact.astype(np.float16).astype(np.float32))
        int8 = torch.from_numpy(quantiser.decode(quantiser.encode(exact)).astype(np.float32))
        prediction = (half + torch.from_numpy(rng.normal(size=exact.shape).astype(np.float32))).requires_grad_()
        values = {}
        for name, target in (("float16", half), ("int8", int8)):
            loss = torch.nn.functional.mse_loss(prediction, target)
            (gradient,) = torch.autograd.grad(loss, prediction)
            values[name] = (loss.item(), gradient.flatten())
        losses.append(values["float16"][0])
        changes.append(abs(values["int8"][0] - values["float16"][0]))
        cosines.append(torch.nn.functional.cosine_similarity(values["int8"][1].double(), values["float16"][1].double(),
                                                             dim=0).item())  # fmt: skip
    spread = float(np.std(losses))
    return [[f"{batches} x {batch_size} frames [256, 2048], massive channels", f"{np.mean(losses):.4f}",
             f"{spread:.2e}", f"{np.mean(changes):.2e}", f"{np.mean(changes) / spread:.3f}", f"{max(0.0, 1 - min(cosines)):.1e}"]]


def two_trainings(steps: int) -> tuple[list[list[object]], Path | None]:
    from featcache.convert import convert_store
    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec
    from featcache.teachers.registry import resolve_teacher
    from glad_train import PretrainConfig, pretrain
    from glad_train.train import read_metrics

    root = BENCH_DIR / "data" / "int8-teacher-rows"
    folder = BENCH_DIR / "int8-training"
    shutil.rmtree(folder, ignore_errors=True)
    teacher = resolve_teacher("vggt-tiny", random_init=True, grid=(16, 16))
    half = extract(SourceSpec(root=str(root)), teacher, ExtractOptions(out=str(folder / "float16.zarr"),
                                                                      frames_per_shard=8, progress=False)).store  # fmt: skip
    convert_store(half, folder / "int8.zarr", "int8", array="features")
    curves = {}
    for name in ("float16", "int8"):
        config = PretrainConfig(cache=str(folder / f"{name}.zarr"), out=str(folder / f"run-{name}"), steps=steps,
                                batch_size=4, progress=False, plot=False, seed=0)  # fmt: skip
        pretrain(config)
        curves[name] = [(r["step"], r["loss"], r["distill"]) for r in read_metrics(folder / f"run-{name}" / "metrics.jsonl")
                        if "loss" in r]  # fmt: skip
    difference = [abs(a[2] - b[2]) / a[2] for a, b in zip(curves["float16"], curves["int8"])]
    rows = [[steps, f"{curves['float16'][-1][1]:.4f}", f"{curves['int8'][-1][1]:.4f}", f"{curves['float16'][-1][2]:.5f}",
             f"{curves['int8'][-1][2]:.5f}", f"{max(difference):.2e}"]]  # fmt: skip
    try:
        from matplotlib.figure import Figure
    except ImportError:
        return rows, None
    figure = Figure(figsize=(7, 3.5))
    axes = figure.subplots(1, 2)
    for name, style in (("float16", "-"), ("int8", "--")):
        steps_, loss, distill = zip(*curves[name])
        axes[0].plot(steps_, loss, style, label=name)
        axes[1].plot(steps_, distill, style, label=name)
    axes[0].set_title("loss (actions + distillation)")
    axes[1].set_title("distillation (MSE)")
    for ax in axes:
        ax.set_xlabel("step")
        ax.legend()
    figure.tight_layout()
    path = BENCH_DIR / "int8_training.png"
    figure.savefig(path, dpi=100)
    return rows, path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32, help="frames of each error and throughput measurement")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=40, help="steps of each of the two trainings")
    args = parser.parse_args()
    machine_header("int8 target arrays against float16 (issue 25)")
    rng = np.random.default_rng(0)
    print("## Error per token row (relative L2), 1 − cosine, and the error on ordinary and outlier channels\n")
    print("The quantiser is fitted (its mean) on the first quarter of the frames, as a store fits it on its first "
          "shard; trained-VGGT rows were not available here.\n")
    found = []
    for name, rows in (("VGGT-shaped, Gaussian", vggt_rows(rng, args.frames, massive=False)),
                       ("VGGT-shaped, massive", vggt_rows(rng, args.frames, massive=True)),
                       ("tiny teacher's rows [256, 128]", tiny_teacher_rows(args.frames))):  # fmt: skip
        found += errors(name, rows, rows[: max(1, len(rows) // 4)])
    table(["rows", "stored as", "rel. L2 mean", "p99", "max", "1 − cos", "ordinary channels", "outlier channels"],
          found)
    print("## Bytes per frame and throughput (VGGT-shaped rows with massive channels, one camera)\n")
    table(["store", "bytes/frame", "MiB/frame", "write frames/s", "read frames/s", "write speed / float16's",
           "read speed / float16's"], throughput(vggt_rows(rng, args.frames, massive=True), args.rounds))
    print("## The distillation loss with int8 against float16 targets, same batches and predictions\n")
    table(["batches", "loss (float16)", "batch-to-batch std", "mean abs Δloss", "Δloss / std",
           "1 − gradient cosine (worst batch)"],
          loss_effect(8, 8))
    print("## Two short glad-train runs (tiny student), the same store as float16 and converted to int8\n")
    rows, plot = two_trainings(args.steps)
    table(["steps", "final loss (float16)", "final loss (int8)", "final distill (float16)", "final distill (int8)",
           "max relative distill difference"], rows)
    if plot:
        print(f"loss curves: {plot}")


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(took {time.perf_counter() - started:.0f} s)")
