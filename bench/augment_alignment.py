"""Augmented views, aligned targets: how close the cropped cached target is to the teacher run on the augmented view.

UniVLA's training augmentation (``glad_train.data.UniVLAAugment``: a square crop of 90 % of the area at a random
offset, resized back, then colour jitter) shows the student a view the cached target (extracted from the whole
frame) does not describe. An online teacher would see the view itself. Measured here, on the procedural sample
frames (256x256, no real photographs offline) with a small random-weight VGGT, per frame and draw:

* the teacher's 16x16 target of the augmented view (the image the student sees, as ``teacher.targets`` takes it:
  resized to 518 wide, pooled 16x16) — the reference;
* against the cached 16x16 target of the whole frame as it is (*unaligned*), resampled to the view's crop box with
  ``crop_targets`` (*aligned*), and resampled from a finer cached grid (32x32, and the native 37x37 patch grid) with
  ``crop_targets(..., out_grid=(16, 16))``.

Mean token cosine over all tokens, frames and draws, and the error ratio (1 - cos aligned) / (1 - cos unaligned).
Two augmentations: the full one (crop + jitter; the jitter changes the teacher's view, which no resampling of the
cached target can follow) and crop only (the same boxes, no jitter), which isolates the geometric alignment. Two
references: jitter only (the full box; what the jitter alone costs) and the target of a frame of another episode
(what an unrelated target scores with this random teacher).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from _common import CAMERA, bench_teacher_spec, machine_header, sample_dataset, table  # noqa: E402

SIZE = (256, 256)
GRID = (16, 16)
FINE = (32, 32)
NATIVE = (37, 37)  # VGGT's patch grid of a square frame (518 / 14)


def to_uint8(image: torch.Tensor) -> torch.Tensor:
    """float [0, 1] → uint8 as ``UniVLAAugment`` ends (TF's saturating conversion: x 255.5, truncate)."""
    return (image * 255.5).clamp(0, 255).to(torch.uint8)


def cosines(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``[N, Np, D]`` x2 → ``[N, Np]`` token cosines (float64)."""
    return F.cosine_similarity(a.double(), b.double(), dim=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8, help="sample episodes (each a different scene)")
    parser.add_argument("--per-episode", type=int, default=4, help="frames taken per episode, evenly spaced")
    parser.add_argument("--draws", type=int, default=4, help="augmentation draws per frame (epochs 0..draws-1)")
    parser.add_argument("--teacher", choices=["bench", "tiny"], default="bench",
                        help="bench: bench/_common.py BENCH_TEACHER (width 192); tiny: the vggt-tiny preset (64)")
    parser.add_argument("--seed", type=int, default=0, help="the augmentation's seed")
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error("--episodes must be at least 2 (the unrelated reference takes a frame of another episode)")

    from featcache.sources import SourceSpec, open_source
    from featcache.teachers.registry import build_teacher, resolve_teacher
    from glad_train.data import UniVLAAugment, crop_targets, photometric, resized_crop

    began = time.perf_counter()
    machine_header("Augmented views: cached targets unaligned, aligned by crop_targets, and from a finer grid")
    length = 16
    root = sample_dataset(f"augment-256-{args.episodes}", [length] * args.episodes, SIZE)
    source = open_source(SourceSpec(root=str(root)))
    positions = np.linspace(0, length - 1, args.per_episode).round().astype(int)
    frames = np.concatenate([source.frames(CAMERA, e, 0, e.length)[positions] for e in source.info.episodes])
    n = len(frames)
    images = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()  # [N, 3, H, W] uint8

    def spec(grid):
        if args.teacher == "tiny":
            return resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=grid)
        return bench_teacher_spec(grid)

    teachers = {grid: build_teacher(spec(grid)) for grid in (GRID, FINE, NATIVE)}
    forwards = 0

    def run(grid, views: torch.Tensor) -> torch.Tensor:
        """uint8 ``[M, 3, H, W]`` views → the teacher's ``[M, Np, D]`` targets at ``grid``."""
        nonlocal forwards
        windows = views.permute(0, 2, 3, 1).numpy()[:, None]
        forwards += len(windows)
        return torch.cat([teachers[grid].targets(windows[i : i + args.batch_size])
                          for i in range(0, len(windows), args.batch_size)])

    cached = {grid: run(grid, images) for grid in (GRID, FINE, NATIVE)}  # what a cache of each grid stores
    augment = UniVLAAugment(seed=args.seed)
    unit = images.float() / 255

    # Per draw: the boxes, the full augmentation (crop + jitter) and the crop alone (same boxes).
    boxes, full_views, crop_views = [], [], []
    for draw in range(args.draws):
        for i in range(n):
            view, box = augment(images[i], draw, i)
            full_views.append(view)
            crop_views.append(to_uint8(resized_crop(unit[i], box).clamp(0, 1)))
            boxes.append(box)
    boxes_t = torch.tensor(boxes, dtype=torch.float64)

    def repeat(targets: torch.Tensor) -> torch.Tensor:
        """One copy per draw: frame ``i`` of draw ``d`` is row ``d*n + i``, as the views are."""
        return targets.repeat(args.draws, 1, 1)

    unaligned_16 = repeat(cached[GRID])
    aligned_16 = crop_targets(unaligned_16, GRID, boxes_t)
    aligned_32 = crop_targets(repeat(cached[FINE]), FINE, boxes_t, out_grid=GRID)
    aligned_37 = crop_targets(repeat(cached[NATIVE]), NATIVE, boxes_t, out_grid=GRID)
    candidates = [  # (what the cache stores and how it is used, its tokens per frame, the target)
        ("cached 16x16, unaligned (as is)", GRID, unaligned_16),
        ("cached 16x16, aligned (crop_targets)", GRID, aligned_16),
        ("cached 32x32, aligned, pooled to 16x16", FINE, aligned_32),
        ("cached 37x37 (native patches), aligned, to 16x16", NATIVE, aligned_37),
    ]
    references = {"full": run(GRID, torch.stack(full_views)), "crop": run(GRID, torch.stack(crop_views))}
    jitter_only = run(GRID, torch.stack([
        to_uint8(photometric(unit[i], augment.draw(draw, i, SIZE)[1]))
        for draw in range(args.draws) for i in range(n)]))
    eval_box = torch.tensor(augment.eval_view(images[0])[1], dtype=torch.float64)
    eval_reference = run(GRID, torch.stack([augment.eval_view(images[i])[0] for i in range(n)]))
    other = repeat(cached[GRID].roll(args.per_episode, dims=0))  # a frame of the next episode

    def per_draw(cos: torch.Tensor) -> torch.Tensor:
        return cos.reshape(args.draws, -1).mean(1)

    rows = []
    for name, augmentation in (("crop + jitter (UniVLA)", "full"), ("crop only", "crop")):
        reference = references[augmentation]
        base = per_draw(cosines(unaligned_16, reference))
        for label, grid, candidate in candidates:
            cos = per_draw(cosines(candidate, reference))
            ratio = (1 - cos) / (1 - base)
            rows.append([name, label, f"{grid[0] * grid[1] / (GRID[0] * GRID[1]):.2f}x", f"{cos.mean():.4f}",
                         f"{ratio.mean():.3f} ({ratio.min():.3f}–{ratio.max():.3f})"])
    print(f"{n} frames ({args.episodes} episodes x {args.per_episode}) x {args.draws} draws; teacher "
          f"{args.teacher}; mean token cosine to the teacher on the augmented view (16x16 tokens); error ratio "
          "(1 - cos) / (1 - cos unaligned), mean over draws (range over draws)")
    print()
    table(["augmentation", "target", "bytes", "mean cosine", "error / unaligned"], rows)

    crop_ref = references["crop"]
    unaligned, aligned16, aligned32 = (cosines(t, crop_ref) for t in (unaligned_16, aligned_16, aligned_32))
    better = (aligned32.mean(1) > aligned16.mean(1)).double().mean()
    ring = torch.zeros(GRID, dtype=torch.bool)
    ring[0], ring[-1], ring[:, 0], ring[:, -1] = True, True, True, True
    eval_unaligned = cosines(cached[GRID], eval_reference).mean()
    eval_aligned = cosines(crop_targets(cached[GRID], GRID, eval_box), eval_reference).mean()
    refs = [
        ["jitter only (full box): cached 16x16 vs teacher on the jittered frame",
         f"{cosines(cached[GRID].repeat(args.draws, 1, 1), jitter_only).mean():.4f}"],
        ["eval view (centre 90 %, no jitter): cached 16x16 unaligned", f"{eval_unaligned:.4f}"],
        ["eval view: cached 16x16 aligned to the centre box", f"{eval_aligned:.4f}"],
        ["unrelated: another episode's cached 16x16 vs the crop-only view", f"{cosines(other, crop_ref).mean():.4f}"],
        ["crop only, the outer ring of 60 tokens: unaligned / aligned 16x16 / aligned 32x32",
         " / ".join(f"{c.reshape(-1, *GRID)[:, ring].mean():.4f}" for c in (unaligned, aligned16, aligned32))],
        ["crop only, the 14x14 interior: unaligned / aligned 16x16 / aligned 32x32",
         " / ".join(f"{c.reshape(-1, *GRID)[:, ~ring].mean():.4f}" for c in (unaligned, aligned16, aligned32))],
        ["crop only: share of (frame, draw) pairs where aligned 32x32 beats aligned 16x16", f"{better:.2f}"],
    ]
    table(["reference", "value (mean cosine)"], refs)
    print(f"{forwards} teacher forwards, {time.perf_counter() - began:.0f} s in all")


if __name__ == "__main__":
    main()
