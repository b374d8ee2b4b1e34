"""Stage 5, the cache's saving: a training step with cached targets against the same step running the teacher.

Measured here, side by side in one run (rounds alternating): glad_train's ``tiny`` student (UniVLA's layout at toy
sizes: 224x224 frames, 14 px patches, 16x16 = 256 image tokens) trained with AdamW on the same batches, either
* cached: each step reads its batch's targets from the feature store (``store.targets``), then forward + backward
  + optimiser step, or
* online: each step runs the teacher (the same config the store was extracted with; forward only, no grad,
  ``teacher.targets`` on the batch's 256x256 frames: preprocess + forward + pool), then the same step.
Frames are decoded once beforehand for both (decode is common to both paths and is stage 2's subject).
Then the paper-scale estimate from FLOPs: VGGT-1B (computed from its config: ≈ 3.05 TFLOPs per 518x518 frame)
against UniVLA-7B's forward + backward (6 x params x tokens).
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

from _common import (BENCH_DIR, CAMERA, bench_teacher_spec, interleaved, machine_header, median,  # noqa: E402
                     sample_dataset, table, training_step, vggt_flops_per_frame)

# Paper scale (the figures): the UniVLA-7B student, BridgeData V2, 45 epochs.
STUDENT_PARAMS = 7_541_237_184
STUDENT_TOKENS = 1 + 256 + 39  # BOS + image tokens + prompt, instruction, 4 action tokens and </s>
FRAMES = 2.3e6
EPOCHS = 45
H100_BF16 = 989e12  # dense bf16 peak, for an illustrative GPU-hours figure
MFU = 0.4


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=6, help="timed steps per path per round")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()

    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec, open_source
    from featcache.store import open_store
    from featcache.teachers.registry import load_teacher
    from featcache.teachers.vggt import PRESETS
    from glad_train.data import (BinnedActions, Collate, GladDataset, PairedSpec, StudentView, action_bounds,
                                 load_tokenizer, open_paired, teacher_crop)
    from glad_train.model import IMAGE_SIZE, GladModel, make_student

    machine_header("Stage 5: the cache's saving (cached targets vs teacher online)")
    root = sample_dataset("pipeline-256", [64, 64], (256, 256))
    spec = bench_teacher_spec()
    cache = BENCH_DIR / "stores" / "saving.zarr"
    extract(SourceSpec(root=str(root)), spec, ExtractOptions(out=str(cache), batch_size=8, overwrite=True,
                                                             progress=False))
    paired = open_paired(str(cache), str(root))
    store = open_store(cache)
    teacher = load_teacher(spec, "cpu")

    tokenizer = load_tokenizer(None)  # the tiny preset's built-in byte tokenizer
    low, high = action_bounds(str(root))
    actions = BinnedActions("action", tokenizer.bins_start, low, high)
    view = StudentView(teacher_crop(*paired.frame_shape, paired.preprocessing))
    n_batches = args.steps
    frames = np.random.default_rng(0).permutation(paired.info.num_frames)[: n_batches * args.batch_size]
    dataset = GladDataset(PairedSpec(str(root), str(cache), CAMERA, view), frames, tokenizer, actions)
    collate = Collate(tokenizer.pad_id)
    batches = [collate([dataset[i] for i in range(b * args.batch_size, (b + 1) * args.batch_size)])
               for b in range(n_batches)]
    source = open_source(SourceSpec(root=str(root)))
    decoded = np.concatenate([source.frames(CAMERA, e, 0, e.length) for e in source.info.episodes])
    raw = [decoded[batch["index"].numpy()][:, None] for batch in batches]  # [B, 1, 256, 256, 3] per batch

    torch.manual_seed(0)
    student = make_student("tiny", None, tokenizer.size, tokenizer.pad_id)
    model = GladModel(student, paired.feature_dim)
    model.train()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    step = training_step(model, optimizer, ("pixels", "input_ids", "attention_mask", "labels"))

    def cached() -> None:
        for batch in batches:
            rows = np.sort(batch["index"].numpy())
            order = np.argsort(np.argsort(batch["index"].numpy()))
            step(batch, torch.from_numpy(store.targets(CAMERA, rows)[order]))

    def online() -> None:
        for batch, frames_uint8 in zip(batches, raw, strict=True):
            with torch.no_grad():
                targets = teacher.targets(frames_uint8).to(torch.float16)
            step(batch, targets)

    # The two paths train on the same targets: the store holds exactly what the teacher computes (float16).
    check = teacher.targets(raw[0]).to(torch.float16)
    assert torch.equal(check, batches[0]["targets"]), "cached targets differ from the teacher's"
    cached()  # warm-up
    online()
    seconds = interleaved({"cached": cached, "online": online}, args.rounds)
    t_cached = median(seconds["cached"]) / n_batches
    t_online = median(seconds["online"]) / n_batches
    cfg = spec.config
    print(f"student: glad_train tiny ({sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters with its "
          f"alignment head, {student.num_patches} image tokens at {IMAGE_SIZE}x{IMAGE_SIZE}); "
          f"teacher: VGGT architecture {cfg.embed_dim}-d (random weights, fp32, 518x518 input); batch "
          f"{args.batch_size}, {n_batches} steps per path per round, median of {args.rounds} rounds\n")
    table(["path", "ms / step", "samples/s", "step time / cached"], [
        ["cached targets (store read + student step)", 1000 * t_cached, args.batch_size / t_cached, 1.0],
        ["teacher online (teacher.targets + student step)", 1000 * t_online, args.batch_size / t_online,
         t_online / t_cached],
    ])
    print(f"measured here: the online step costs {t_online / t_cached:.1f}x the cached step; the cache saves "
          f"{1 - t_cached / t_online:.1%} of the step time (per round: "
          + ", ".join(f"{o / c:.1f}x" for c, o in zip(seconds["cached"], seconds["online"], strict=True)) + ")\n")

    # Paper scale, from FLOPs.
    teacher_flops = vggt_flops_per_frame(PRESETS["vggt-1b"])
    student_flops = 6 * STUDENT_PARAMS * STUDENT_TOKENS
    online_total = EPOCHS * FRAMES * (student_flops + teacher_flops)
    cached_total = EPOCHS * FRAMES * student_flops + FRAMES * teacher_flops
    saved = online_total - cached_total
    hours = saved / (H100_BF16 * MFU) / 3600
    table(["paper scale (estimate from FLOPs)", "value"], [
        ["VGGT-1B forward per 518x518 frame (from its config)", f"{teacher_flops / 1e12:.2f} TFLOPs"],
        [f"student forward + backward per sample (6 x {STUDENT_PARAMS / 1e9:.1f} B x {STUDENT_TOKENS} tokens)",
         f"{student_flops / 1e12:.2f} TFLOPs"],
        ["teacher-online step / cached step", f"{(student_flops + teacher_flops) / student_flops:.3f}"],
        [f"teacher online, {EPOCHS} epochs x {FRAMES / 1e6:.1f} M frames",
         f"{EPOCHS * FRAMES * teacher_flops:.3g} FLOPs"],
        ["teacher once (the cache)", f"{FRAMES * teacher_flops:.3g} FLOPs"],
        ["saved", f"{saved:.3g} FLOPs = {saved / online_total:.1%} of online training, "
                  f"{1 / EPOCHS:.1%} of the teacher's online cost left"],
        [f"saved, illustrative: H100 bf16 dense {H100_BF16 / 1e12:.0f} TFLOP/s at {MFU:.0%} MFU",
         f"≈ {hours:,.0f} GPU-hours"],
    ])
    shutil.rmtree(cache, ignore_errors=True)


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(stage 5 took {time.perf_counter() - started:.0f} s)")
