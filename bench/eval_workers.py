"""glad-train eval's environment workers: policy steps per second and episodes per hour with N = 1 and 2 workers,
the tiny post-trained policy, real LIBERO (libero_spatial task 0, 256² agentview rendered through EGL).

Each run is a fresh output folder with the same episodes (``--trials`` init states, ``--max-steps`` policy steps
each, so every episode has the same length whatever it does). Steps per second count the lockstep loop (from the
first batched policy call to the last: the env resets between episodes included); episodes per hour the whole run,
env builds included (one per worker).
Then what one H100 gives per suite for UniVLA-7B, from FLOPs, beside the simulator's cost.

Usage: python bench/eval_workers.py [--export demo-output/posttrain/checkpoints/step_00000006] [--trials 4]
       [--max-steps 8] (make demo writes that export)
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import BENCH_DIR, machine_header, table  # noqa: E402

from glad_train.eval.run import EvalOptions, evaluate  # noqa: E402

# UniVLA-7B per policy step: its LLaMA-2-7B over BOS + 256 image tokens + the prompt (~35 tokens with history), the
# two towers (DINOv2-L 304M, SigLIP-SO400M 400M) over 256 patches, 3 decode steps; 2 FLOPs per parameter and token.
LLM_PARAMS, TOWER_PARAMS, PREFILL_TOKENS, PATCHES = 6.74e9, 0.70e9, 292, 256
H100_BF16_FLOPS, H100_BYTES_PER_S, UTILISATION = 989e12, 3.35e12, 0.5
STEPS_PER_EPISODE, EPISODES_PER_SUITE = 290, 500  # the notes' average over the suites; 10 tasks x 50 trials


def run(export: str, workers: int, trials: int, max_steps: int) -> dict[str, float]:
    out = BENCH_DIR / "eval_workers" / f"n{workers}"
    shutil.rmtree(out, ignore_errors=True)
    stamps: list[float] = []
    steps = [0]

    def observe(step) -> None:
        stamps.append(time.perf_counter())
        steps[0] += len(step.actions)

    start = time.perf_counter()
    evaluate(EvalOptions(export=export, tasks=[0], trials=trials, max_steps=max_steps, num_steps_wait=1,
                         workers=workers, device="cpu", out=str(out), progress=False), observer=observe)  # fmt: skip
    wall = time.perf_counter() - start
    stepping = stamps[-1] - stamps[0]
    return {"workers": workers, "policy_steps": steps[0], "steps_per_s": (steps[0] - 1) / stepping,
            "episodes_per_h": trials / wall * 3600, "wall_s": wall}  # fmt: skip


def h100_estimate() -> list[list[str]]:
    prefill = 2 * (LLM_PARAMS * PREFILL_TOKENS + TOWER_PARAMS * PATCHES) / (H100_BF16_FLOPS * UTILISATION)
    decode = 3 * 2 * LLM_PARAMS / H100_BYTES_PER_S  # each decode step reads the bf16 weights once
    rows = []
    for batch in (1, 8, 16):
        per_step = (batch * prefill + decode) / batch
        suite_h = per_step * STEPS_PER_EPISODE * EPISODES_PER_SUITE / 3600
        rows.append([str(batch), f"{1000 * per_step:.1f}", f"{1 / per_step:.0f}", f"{suite_h:.2f}"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--export", default="demo-output/posttrain/checkpoints/step_00000006")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=8)
    args = parser.parse_args()
    if not Path(args.export).is_dir():
        print(f"bench/eval_workers.py skipped: --export {args.export} is no folder (make demo writes it)")
        return
    machine_header("glad-train eval: environment workers in lockstep, N = 1 and 2 (bench/eval_workers.py)")
    results = [run(args.export, n, args.trials, args.max_steps) for n in (1, 2)]
    table(["workers", "policy steps", "steps/s", "episodes/h", "wall s"],
          [[str(r["workers"]), str(r["policy_steps"]), f"{r['steps_per_s']:.2f}", f"{r['episodes_per_h']:.0f}",
            f"{r['wall_s']:.0f}"] for r in results])  # fmt: skip
    print(f"\nN = 2 against N = 1: {results[1]['steps_per_s'] / results[0]['steps_per_s']:.2f}x the steps per second")
    print("\nUniVLA-7B on one H100 (bf16, FLOPs at 50 % utilisation, decode bound by weight reads), "
          f"{STEPS_PER_EPISODE} steps x {EPISODES_PER_SUITE} episodes per suite, policy time only:")
    table(["batch (workers)", "ms per step", "steps/s", "hours per suite"], h100_estimate())


if __name__ == "__main__":
    main()
