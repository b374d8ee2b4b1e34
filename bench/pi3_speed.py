"""Pi3 beside VGGT-1B on the CPU (issue 26): frames/s of each released-size teacher, random weights, one run each.

Each teacher gets the same 256×256 frames, preprocessed its own way (VGGT: 518×518; Pi3: 504×504) and encoded one
frame per forward pass (window 1, the target of GLaD's pretraining), in fp32 on this machine's cores. FLOPs per
frame are counted from the configs (matmuls and attention), so the two rates can be compared per FLOP too. On a GPU,
``bench/gpu_aggregator.py --teacher pi3`` measures the same.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import machine_header, pi3_flops_per_frame, table, vggt_flops_per_frame  # noqa: E402


def teachers(tiny: bool):
    from featcache.teachers.pi3.config import PRESETS as PI3_PRESETS
    from featcache.teachers.pi3.teacher import Pi3Teacher
    from featcache.teachers.pi3.weights import random_pi3
    from featcache.teachers.vggt import PRESETS, TargetSpec, VGGTTeacher
    from featcache.teachers.vggt.weights import random_aggregator

    vggt, pi3 = ("vggt-tiny", "pi3-tiny") if tiny else ("vggt-1b", "pi3")
    yield vggt, lambda: VGGTTeacher(random_aggregator(PRESETS[vggt]), TargetSpec()), vggt_flops_per_frame(PRESETS[vggt])
    yield pi3, lambda: Pi3Teacher(random_pi3(PI3_PRESETS[pi3]), TargetSpec()), pi3_flops_per_frame(PI3_PRESETS[pi3])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2, help="frames timed per teacher (one per forward pass)")
    parser.add_argument("--tiny", action="store_true", help="the tiny presets: checks the script in seconds")
    args = parser.parse_args()
    machine_header("Pi3 beside VGGT-1B on the CPU (random weights, fp32)")
    frames = np.random.default_rng(0).integers(0, 256, (args.frames, 1, 256, 256, 3), dtype=np.uint8)
    rows, rates = [], []
    for name, build, flops in teachers(args.tiny):
        began = time.perf_counter()
        teacher = build()
        built = time.perf_counter() - began
        params = sum(p.numel() for p in teacher.trunk.parameters())
        prepared = [teacher.prepare(frames[i : i + 1]) for i in range(args.frames)]
        with torch.inference_mode():
            teacher.encode(prepared[0])  # warm-up: allocator, kernels
            began = time.perf_counter()
            for images in prepared:
                teacher.encode(images)
            seconds = (time.perf_counter() - began) / args.frames
        rows.append([name, f"{params / 1e6:,.0f} M", "x".join(map(str, prepared[0].shape[-2:])), f"{built:.0f} s",
                     1 / seconds, f"{seconds:.2f}", f"{flops / 1e12:.3g}", flops / seconds / 1e9])  # fmt: skip
        rates.append((1 / seconds, flops))
        del teacher
    print(f"{args.frames} frames of 256x256 per teacher (plus one warm-up), window 1, {torch.get_num_threads()} "
          "threads\n")
    table(["teacher", "trunk parameters", "input", "built in", "frames/s", "s/frame", "TFLOP/frame", "GFLOP/s"],
          rows)
    (vggt_rate, vggt_flops), (pi3_rate, pi3_flops) = rates
    print(f"Pi3 / VGGT: {pi3_rate / vggt_rate:.2f}x the frames/s; {pi3_flops / vggt_flops:.2f}x the FLOPs per frame")


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(took {time.perf_counter() - started:.0f} s)")
