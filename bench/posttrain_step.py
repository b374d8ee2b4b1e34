"""Post-training from the cache: a `glad-train posttrain` step reading its targets and codes from the store, against
the same step with VGGT and the latent action model run online (UniVLA runs its LAM per sample), side by side.

Measured here, rounds alternating, on the same batches: the tiny student with LoRA, UniVLA's action decoder and the
alignment head (glad_train.model.posttrain.PosttrainModel), forward + backward + AdamW step, either
* cached: each step reads its batch's VGGT rows and latent-action codes (rows t and t - 1) from the store, or
* online: each step runs the teacher on the batch's frames and the LAM on the pairs (t, t + 11) and, for the
  samples given a history, (t - 1, t + 10), then the same step.
Frames are decoded beforehand for both. The online codes and targets are checked equal to the store's.
Then the LIBERO-scale estimate from FLOPs: VGGT-1B and the released LAM against UniVLA-7B's forward + backward.

Usage: python bench/posttrain_step.py [--batch-size 4] [--steps 3] [--rounds 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import (BENCH_DIR, CAMERA, bench_teacher_spec, interleaved, machine_header, median,  # noqa: E402
                     sample_dataset, table, training_step, vggt_flops_per_frame)

WINDOW = 12
# LIBERO scale (the figures): 273k frames, UniVLA's 30k steps of 128 samples, the UniVLA-7B student.
FRAMES = 273_465
SAMPLES = 30_000 * 128
STUDENT_PARAMS = 7_541_237_184
STUDENT_TOKENS = 1 + 256 + 45  # BOS, image tokens, the prompt (with history half the time), 4 codes and </s>


def lam_flops_per_pair() -> float:
    """Forward FLOPs of the released LAM's ``vq_encode`` for one pair, the way ``vggt_flops_per_frame`` counts:
    DINOv2 ViT-B/14 (768-d, 12 blocks, 1 + 4 + 256 tokens) on both frames, then the 12-block 768-d encoder over the
    pair's 2 x (256 + 2 x 16) tokens (counted as full attention over them: an upper bound)."""
    def block(d: float, n: int) -> float:
        return 2 * n * (4 * d * d + 8 * d * d) + 4 * n * n * d

    dino = 2 * (2 * 256 * 3 * 14**2 * 768 + 12 * block(768, 261))
    return dino + 12 * block(768, 2 * (256 + 32))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per path per round")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()

    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec, open_source
    from featcache.store import open_store
    from featcache.teachers.lam.spec import FramePairs, frame_pairs
    from featcache.teachers.registry import load_teacher, resolve_teacher
    from featcache.teachers.vggt import PRESETS
    from glad_train.data import (
        ActionStatistics,
        Collate,
        GladDataset,
        LatentActions,
        PairedSpec,
        PosttrainSamples,
        StoreCodes,
        StudentView,
        chunk_frames,
        load_tokenizer,
        open_paired,
        read_actions,
        teacher_crop,
        univla_gripper,
    )
    from glad_train.model import ActionDecoder, apply_lora, make_student
    from glad_train.model.posttrain import PosttrainModel

    machine_header("Post-training from the cache (cached targets and codes vs VGGT and the LAM online)")
    root = sample_dataset("posttrain-256", [32, 32], (256, 256))
    vggt, lam = bench_teacher_spec(), resolve_teacher("univla-lam-tiny", random_init=True, lam_window=WINDOW)
    cache = BENCH_DIR / "stores" / "posttrain.zarr"
    for spec in (vggt, lam):
        extract(SourceSpec(root=str(root)), spec, ExtractOptions(out=str(cache), batch_size=8, overwrite=True,
                                                                 progress=False))  # fmt: skip
    paired = open_paired(str(cache), str(root))
    store, codes = open_store(cache), open_store(cache, array="latent_actions")
    teacher, lam_model = load_teacher(vggt, "cpu"), load_teacher(lam, "cpu")
    tokenizer = load_tokenizer(None)
    info = paired.info
    raw = univla_gripper(read_actions(root, "action", info.num_frames))
    statistics = ActionStatistics.of(raw, len(info.episodes))
    starts = np.repeat([e.start for e in info.episodes], [e.length for e in info.episodes])
    source_codes = StoreCodes(str(cache), CAMERA)
    samples = PosttrainSamples(statistics.normalise(raw).astype(np.float32), starts, source_codes, WINDOW, 0)
    frames = np.random.default_rng(0).permutation(chunk_frames(info, [0, 1], WINDOW))[: args.steps * args.batch_size]
    view = StudentView(teacher_crop(*paired.frame_shape, paired.preprocessing))
    dataset = GladDataset(PairedSpec(str(root), str(cache), CAMERA, view), frames, tokenizer,
                          LatentActions(source_codes, tokenizer.act_ids), posttrain=samples)  # fmt: skip
    collate = Collate(tokenizer.pad_id)
    batches = [collate([dataset[i] for i in range(b * args.batch_size, (b + 1) * args.batch_size)])
               for b in range(args.steps)]
    source = open_source(SourceSpec(root=str(root)))
    decoded = np.concatenate([source.frames(CAMERA, e, 0, e.length) for e in source.info.episodes])
    online_inputs = []
    for batch in batches:
        index = batch["index"].numpy()
        history = [i for i, ids in zip(index, batch["input_ids"], strict=True)
                   if any(int(t) in tokenizer.act_ids for t in ids[:-5])]  # fmt: skip
        pairs = FramePairs.join([frame_pairs(source, CAMERA, int(t), int(t) + 1, WINDOW) for t in index]
                                + [frame_pairs(source, CAMERA, int(t) - 1, int(t), WINDOW) for t in history])
        online_inputs.append((decoded[index][:, None], pairs, np.concatenate([index, np.asarray(history) - 1])))

    torch.manual_seed(0)
    student = apply_lora(make_student("tiny", None, tokenizer.size, tokenizer.pad_id), rank=4)
    width = student.language_model.config.hidden_size
    model = PosttrainModel(student, ActionDecoder(width, 64, WINDOW), paired.feature_dim, tokenizer.pad_id)
    model.train()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3.5e-4)
    step = training_step(model, optimizer, ("pixels", "input_ids", "attention_mask", "labels", "actions"))

    def cached() -> None:
        for batch in batches:
            index = batch["index"].numpy()
            order = np.argsort(np.argsort(index))
            targets = torch.from_numpy(store.targets(CAMERA, np.sort(index))[order])
            codes.targets(CAMERA, np.sort(index))  # what the items read (history rows: one more read each)
            step(batch, targets)

    def online() -> None:
        for batch, (frames_uint8, pairs, rows) in zip(batches, online_inputs, strict=True):
            with torch.no_grad():
                targets = teacher.targets(frames_uint8).to(torch.float16)
            lam.compute(lam_model, pairs, 8, rows, CAMERA)
            step(batch, targets)

    frames_uint8, pairs, rows = online_inputs[0]
    assert np.array_equal(lam.compute(lam_model, pairs, 8, rows, CAMERA), codes.targets(CAMERA, rows)), \
        "online codes differ from the store's"
    assert torch.equal(teacher.targets(frames_uint8).to(torch.float16),
                       torch.from_numpy(store.targets(CAMERA, batches[0]["index"].numpy()))), "targets differ"
    cached()  # warm-up
    online()
    seconds = interleaved({"cached": cached, "online": online}, args.rounds)
    t_cached, t_online = (median(seconds[k]) / args.steps for k in ("cached", "online"))
    print(f"student: glad_train tiny with LoRA (rank 4), UniVLA's action decoder (64-d) and the alignment head; "
          f"teacher: VGGT architecture 192-d (random weights, 518x518); LAM: the tiny preset; batch {args.batch_size}, "
          f"{args.steps} steps per path per round, median of {args.rounds} rounds\n")
    table(["path", "ms / step", "samples/s", "step time / cached"], [
        ["cached (store reads + step)", 1000 * t_cached, args.batch_size / t_cached, 1.0],
        ["online (VGGT + LAM + step)", 1000 * t_online, args.batch_size / t_online, t_online / t_cached],
    ])

    teacher_flops, lam_flops = vggt_flops_per_frame(PRESETS["vggt-1b"]), lam_flops_per_pair()
    student_flops = 6 * STUDENT_PARAMS * STUDENT_TOKENS
    per_sample_online = teacher_flops + 1.5 * lam_flops  # the target pair, and a history pair half the time
    online_total = SAMPLES * (student_flops + per_sample_online)
    cached_total = SAMPLES * student_flops + FRAMES * (teacher_flops + lam_flops)
    table(["LIBERO scale (estimate from FLOPs)", "value"], [
        ["VGGT-1B forward per 518x518 frame", f"{teacher_flops / 1e12:.2f} TFLOPs"],
        ["released LAM vq_encode per pair (upper bound)", f"{lam_flops / 1e12:.3f} TFLOPs"],
        [f"UniVLA-7B forward + backward per sample ({STUDENT_TOKENS} tokens)", f"{student_flops / 1e12:.2f} TFLOPs"],
        ["online step / cached step", f"{(student_flops + per_sample_online) / student_flops:.3f}"],
        [f"online: 30k steps x 128 samples = {SAMPLES / 1e6:.2f} M samples", f"{SAMPLES * per_sample_online:.3g} FLOPs"],
        [f"the cache: {FRAMES:,} frames once", f"{FRAMES * (teacher_flops + lam_flops):.3g} FLOPs"],
        ["saved", f"{online_total - cached_total:.3g} FLOPs = {(online_total - cached_total) / online_total:.1%} "
                  "of online post-training"],
    ])


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(post-training bench took {time.perf_counter() - started:.0f} s)")
