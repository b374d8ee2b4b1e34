"""Latent actions on the CPU: frames/s of UniVLA's latent action model (released size, random weights) through
``featcache extract``, and what sharing each frame's DINOv2 features between its two pairs saves.

Side by side in one run, on the same frames: ``shared`` (the extraction's path: DINOv2 once per frame, then the
encoder per pair) against ``per pair`` (UniVLA's ``vq_encode`` per pair, DINOv2 twice per frame), model only; then
the whole extraction (decode, resize, model, write) over a generated dataset, in-process with the default threads.

Usage: python bench/lam_speed.py [--frames 16] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time

import numpy as np
import torch
from _common import BENCH_DIR, CAMERA, best, interleaved, machine_header, sample_dataset, table

WINDOW = 10


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=16, help="Frames of the generated dataset (two episodes).")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    machine_header("Latent actions on the CPU: UniVLA's LAM (288 M parameters, random weights)")

    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec, open_source
    from featcache.teachers.lam.spec import frame_pairs
    from featcache.teachers.registry import resolve_teacher

    half = args.frames // 2
    root = sample_dataset(f"lam-{args.frames}", [half, args.frames - half], image_size=(256, 256))
    spec = resolve_teacher("univla-lam", random_init=True, lam_window=WINDOW)
    model = spec.build("cpu")
    source = open_source(SourceSpec(root=str(root)))
    pairs = frame_pairs(source, CAMERA, 0, args.frames, WINDOW)

    def shared() -> np.ndarray:
        return spec.compute(model, pairs, 8, np.arange(args.frames), CAMERA)

    def per_pair() -> np.ndarray:
        codes = []
        with torch.inference_mode():
            for i in range(0, len(pairs), 8):
                videos = torch.from_numpy(pairs.frames[pairs.pairs[i : i + 8]]).permute(0, 1, 4, 2, 3).float() / 255
                codes.append(model.vq_encode(videos).indices.numpy())
        return np.concatenate(codes)

    assert np.array_equal(shared(), per_pair()), "sharing DINOv2 features changed a code"
    times = interleaved({"shared": shared, "per pair": per_pair}, args.rounds)
    rows = [[name, f"{args.frames / best(seconds):.2f}", f"{best(seconds) / args.frames * 1000:.0f}"]
            for name, seconds in times.items()]  # fmt: skip
    print(f"\nModel only, {args.frames} frames (pairs at window {WINDOW}), batch 8, best of {args.rounds}:\n")
    table(["path", "frames/s", "ms per frame"], rows)
    print(f"\nsharing DINOv2 features: {best(times['per pair']) / best(times['shared']):.2f}x the per-pair rate")

    out = BENCH_DIR / "lam.zarr"
    shutil.rmtree(out, ignore_errors=True)
    began = time.perf_counter()
    summary = extract(SourceSpec(root=str(root)), spec, ExtractOptions(out=str(out), progress=False, batch_size=8))
    seconds = time.perf_counter() - began
    frames = summary.frames
    print(f"\n`featcache extract --teacher univla-lam` end to end, {frames} frames ({len(source.info.cameras)} camera, "
          f"default threads): {frames / seconds:.2f} frames/s, {seconds:.1f} s including start-up")
    print(json.dumps({"model_shared_fps": args.frames / best(times["shared"]),
                      "model_per_pair_fps": args.frames / best(times["per pair"]),
                      "extract_fps": frames / seconds}))  # fmt: skip


if __name__ == "__main__":
    main()
