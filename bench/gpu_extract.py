"""The GPU run in one script (issue 11, part 5): the teacher alone, then `featcache extract --device cuda` against it,
then UniVLA's latent action model on the card (issue 16).

    python bench/gpu_extract.py             # on a CUDA machine; about 3 minutes on an H100
    python bench/gpu_extract.py --dry-run   # the same steps on the CPU with the tiny teacher, in seconds

1. The teacher alone (``bench/gpu_aggregator.py``'s sweep): VGGT-1B, random weights, 518x518, per precision and
   batch size: frames/s, MFU, peak activation memory beside the estimate.
2. End to end: ``featcache sample-dataset`` (256x256, two video cameras) at two sizes, then ``featcache extract
   --teacher vggt-1b --random-init --device cuda --workers 0`` over each. The difference between the two runs gives
   the marginal rate, free of start-up (imports, the 909 M-parameter random init, CUDA's first kernels), and that
   is set against the teacher alone at the same batch size and the precision extract runs it at.
3. The latent action model (released size, random weights, fp32) over frame pairs at window 10, DINOv2 shared per
   frame as the extraction runs it: frames/s per batch size.
Everything is printed as Markdown tables under the card's name (``torch.cuda.get_device_name``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from gpu_aggregator import (  # noqa: E402
    add_arguments,
    aggregator_stage,
    card_name,
    cuda_or_exit,
    parse_list,
    random_teacher,
    time_encode,
)

TARGET_RATIO = 0.9  # issue 11: end to end at least 0.9 of the teacher alone


def featcache_command() -> str:
    beside = Path(sys.executable).with_name("featcache")
    found = str(beside) if beside.exists() else shutil.which("featcache")
    if found is None:
        raise SystemExit("the featcache command is not installed beside this Python nor on PATH")
    return found


def run_quiet(command: list[str]) -> float:
    """Wall seconds of ``command``; its output is shown only if it fails."""
    began = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode:
        sys.stderr.write(done.stdout + done.stderr)
        raise SystemExit(f"failed ({done.returncode}): {' '.join(command)}")
    return time.perf_counter() - began


def end_to_end_stage(args: argparse.Namespace, device: torch.device, workdir: Path) -> None:
    from _common import table
    from featcache.teachers.vggt import default_precision

    featcache = featcache_command()
    teacher_name = "vggt-tiny" if args.dry_run else "vggt-1b"
    sizes = [1, 2] if args.dry_run else [int(e) for e in parse_list(args.episodes)]
    image_size = "64x64" if args.dry_run else args.image_size
    batch = 2 if args.dry_run else args.extract_batch
    runs = []
    for episodes in sizes:
        root, out, summary = (workdir / f"{kind}-{episodes}" for kind in ("dataset", "store.zarr", "summary.json"))
        run_quiet([featcache, "sample-dataset", str(root), "--episodes", str(episodes), "--image-size", image_size])
        wall = run_quiet([
            featcache, "extract", "--root", str(root), "--teacher", teacher_name, "--random-init",
            "--device", device.type, "--workers", "0", "--batch-size", str(batch), "--out", str(out),
            "--summary", str(summary),
        ])
        result = json.loads(summary.read_text())
        runs.append((episodes, result["frames"], result["seconds"], wall))

    # The precision extract's teacher runs at: the registry builds it with the device's default.
    precision = default_precision(device)
    teacher = random_teacher(teacher_name, device, precision)
    teacher_fps, _ = time_encode(teacher, batch, *((1, 0) if args.dry_run else (args.steps, args.warmup)))

    (small, small_frames, small_s, _), (large, large_frames, large_s, _) = runs[0], runs[-1]
    # A larger run that took no longer says only that start-up noise swamped the difference: no rate then.
    marginal = (large_frames - small_frames) / (large_s - small_s) if large_s > small_s else float("nan")
    print(f"## End to end: featcache extract --teacher {teacher_name} --random-init --device {device.type} "
          f"--workers 0 --batch-size {batch}, sample datasets {image_size} (two cameras), teacher {precision}\n")
    rows = [[f"extract, {e} episodes", f, s, wall, f / s] for e, f, s, wall in runs]
    rows.append([f"extract, marginal ({large} minus {small} episodes)", large_frames - small_frames,
                 large_s - small_s, "", marginal])
    rows.append([f"teacher alone (encode, batch {batch})", "", "", "", teacher_fps])
    table(["run", "frames (all cameras)", "extract seconds", "wall s (with process start)", "frames/s"], rows)
    ratio = marginal / teacher_fps
    verdict = "met" if ratio >= TARGET_RATIO else "MISSED"
    dry = " (dry run: CPU timings of a tiny teacher, meaningless)" if args.dry_run else ""
    print(f"end to end / teacher alone: **{ratio:.2f}** ({verdict}, target >= {TARGET_RATIO}){dry}\n")


def lam_stage(args: argparse.Namespace, device: torch.device) -> None:
    import numpy as np

    from _common import table
    from featcache.teachers.lam.spec import FramePairs
    from featcache.teachers.registry import resolve_teacher

    spec = resolve_teacher("univla-lam-tiny" if args.dry_run else "univla-lam", random_init=True)
    model = spec.build(str(device))
    frames = 8 if args.dry_run else 128
    pixels = np.random.default_rng(0).integers(0, 256, (frames, 224, 224, 3), dtype=np.uint8)
    t = np.arange(frames)
    pairs = FramePairs(pixels, np.stack([t, np.minimum(t + spec.window - 1, frames - 1)], axis=1))
    rows = []
    for batch in (2,) if args.dry_run else (16, 32, 64):
        spec.compute(model, pairs, batch, t, "bench")  # warm-up
        if device.type == "cuda":
            torch.cuda.synchronize()
        began = time.perf_counter()
        spec.compute(model, pairs, batch, t, "bench")  # ends with the codes copied back: synchronised
        rows.append([batch, frames, frames / (time.perf_counter() - began)])
    print(f"## Latent actions: {spec.name} (random weights, fp32), {frames} frames, pairs at window {spec.window}\n")
    table(["batch", "frames", "frames/s"], rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--episodes", default="8,32", help="sample-dataset sizes of the two extract runs")
    parser.add_argument("--image-size", default="256x256", help="HEIGHTxWIDTH of the sample dataset's cameras")
    parser.add_argument("--extract-batch", type=int, default=32, help="extract's --batch-size (and the teacher's)")
    args = parser.parse_args()
    device = cuda_or_exit(args, "bench/gpu_extract.py")
    if isinstance(device, int):
        return device

    from _common import machine_header

    began = time.perf_counter()
    machine_header(f"The GPU run: VGGT teacher and featcache extract on {card_name(device)}")
    print(f"card: **{card_name(device)}**\n")
    aggregator_stage(args, device)
    if device.type == "cuda":
        torch.cuda.empty_cache()  # the sweep's memory back before extract's own process takes the card
    with tempfile.TemporaryDirectory(prefix="gpu-extract-") as workdir:
        end_to_end_stage(args, device, Path(workdir))
    lam_stage(args, device)
    print(f"total {time.perf_counter() - began:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
