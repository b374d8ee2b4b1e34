"""Stage 6 (needs a CUDA GPU): the VGGT-1B teacher over batches of 518x518 frames, per precision and batch size.

    python bench/gpu_aggregator.py --batch 8,16,32,64 --steps 5
    python bench/gpu_aggregator.py --teacher pi3 --batch 8,16,32   # Pi3's trunk on 504x504 frames, the same way

Builds ``VGGTTeacher`` on ``Aggregator(PRESETS["vggt-1b"])`` with random weights (the speed does not depend on the
values; nothing is downloaded) and times ``teacher.encode`` (the forward pass up to the target layer, pooling on the
device) on pinned uint8 ``[B, 1, 3, 518, 518]`` batches, as ``prepare`` hands them over: warm-up, then timed
batches, synchronised. For each precision and batch size it reports frames/s, achieved TFLOP/s (FLOPs per frame
from the config, ≈ 3.05 T), MFU (against the card's nominal dense bf16 rate where the card is known) and the fraction
of the bf16 matmul rate measured here, and the peak activation memory beside ``activation_bytes_per_frame``'s
estimate. ``--dry-run`` runs the same code on the CPU with the tiny teacher, in seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

FRAME_HW = (518, 518)  # already VGGT's crop size: preprocessing leaves it as it is
# Nominal dense bf16 tensor-core TFLOP/s (no sparsity), for MFU; the first fragment found in the card's name wins.
NOMINAL_BF16_TFLOPS = {"H100 PCIe": 756.5, "H100 NVL": 835.5, "H100": 989.4, "H200": 989.4, "A100": 312.0}


@dataclass
class Rate:
    precision: str
    batch: int
    frames_per_s: float | None  # None: out of memory
    activation_gib: float | None
    estimate_gib: float


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def card_name(device: torch.device) -> str:
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (dry run, not a GPU number)"


def nominal_tflops(name: str) -> float | None:
    return next((rate for fragment, rate in NOMINAL_BF16_TFLOPS.items() if fragment in name), None)


def matmul_tflops(device: torch.device, size: int, iters: int) -> float:
    a = torch.randn(size, size, device=device, dtype=torch.bfloat16)
    b = torch.randn(size, size, device=device, dtype=torch.bfloat16)
    for _ in range(3):
        a @ b
    sync(device)
    began = time.perf_counter()
    for _ in range(iters):
        a @ b
    sync(device)
    return 2 * size**3 * iters / (time.perf_counter() - began) / 1e12


def _is_pi3(preset: str) -> bool:
    return preset.startswith("pi3")


def frame_hw(preset: str) -> tuple[int, int]:
    """The teacher's input for 256x256 frames: VGGT's 518 crop, Pi3's 504x504."""
    return (504, 504) if _is_pi3(preset) else FRAME_HW


def teacher_config(preset: str):
    from featcache.teachers.pi3.config import PRESETS as PI3_PRESETS
    from featcache.teachers.vggt import PRESETS

    return PI3_PRESETS[preset] if _is_pi3(preset) else PRESETS[preset]


def flops_per_frame(preset: str) -> float:
    from _common import pi3_flops_per_frame, vggt_flops_per_frame

    config = teacher_config(preset)
    return pi3_flops_per_frame(config, frame_hw(preset)) if _is_pi3(preset) else vggt_flops_per_frame(config)


def random_teacher(preset: str, device: torch.device, precision: str, compile: bool = False):
    """A random-weight teacher built straight on the device (no 909 M-parameter init on the host)."""
    from featcache.teachers.pi3.model import Pi3Trunk
    from featcache.teachers.pi3.teacher import Pi3Teacher
    from featcache.teachers.vggt import Aggregator, TargetSpec, VGGTTeacher

    torch.manual_seed(0)
    trunk_kind, teacher_kind = (Pi3Trunk, Pi3Teacher) if _is_pi3(preset) else (Aggregator, VGGTTeacher)
    with torch.device(device):
        trunk = trunk_kind(teacher_config(preset)).requires_grad_(False)
    return teacher_kind(trunk, TargetSpec(), device=device, precision=precision, compile=compile)


def pinned_batch(batch: int, device: torch.device, hw: tuple[int, int] = FRAME_HW) -> torch.Tensor:
    """What ``VGGTTeacher.prepare`` hands over: uint8 ``[B, 1, 3, H, W]``, pinned when the teacher is on CUDA."""
    images = torch.randint(0, 256, (batch, 1, 3, *hw), dtype=torch.uint8)
    return images.pin_memory() if device.type == "cuda" else images


def time_encode(teacher, batch: int, steps: int, warmup: int, hw: tuple[int, int] = FRAME_HW
                ) -> tuple[float, float | None]:  # fmt: skip
    """(frames/s, peak activation GiB on CUDA) of ``teacher.encode`` over ``steps`` batches after ``warmup``."""
    device = teacher.device
    images = pinned_batch(batch, device, hw)
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        resident = torch.cuda.memory_allocated(device)
    for _ in range(warmup):
        teacher.encode(images)
    sync(device)
    began = time.perf_counter()
    for _ in range(steps):
        teacher.encode(images)
    sync(device)
    elapsed = time.perf_counter() - began
    peak = (torch.cuda.max_memory_allocated(device) - resident) / 2**30 if cuda else None
    return batch * steps / elapsed, peak


def sweep(preset: str, device: torch.device, precisions: list[str], batches: list[int], steps: int, warmup: int,
          compile: bool = False) -> list[Rate]:
    from featcache.teachers.vggt.memory import activation_bytes_per_frame

    rates = []
    for precision in precisions:
        teacher = random_teacher(preset, device, precision, compile)
        # The memory plan is VGGT's (featcache.teachers.vggt.memory); Pi3's is not estimated.
        per_frame = float("nan") if _is_pi3(preset) else activation_bytes_per_frame(teacher.trunk.config,
                                                                                    FRAME_HW, teacher.precision)
        for batch in batches:
            estimate = batch * per_frame / 2**30
            try:
                fps, peak = time_encode(teacher, batch, steps, warmup, frame_hw(preset))
            except torch.OutOfMemoryError:
                rates.append(Rate(precision, batch, None, None, estimate))
                break  # larger batches will not fit either
            rates.append(Rate(precision, batch, fps, peak, estimate))
        del teacher
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return rates


def print_rates(rates: list[Rate], flops: float, device: torch.device, matmul_rate: float, compile: bool) -> None:
    from _common import table

    nominal = nominal_tflops(card_name(device))
    rows = []
    for r in rates:
        if r.frames_per_s is None:
            rows.append([r.precision, r.batch, "out of memory", "", "", "", "", f"{r.estimate_gib:.2f}"])
            continue
        achieved = r.frames_per_s * flops / 1e12
        rows.append([
            r.precision + (" + compile" if compile else ""), r.batch, r.frames_per_s, 1000 / r.frames_per_s,
            achieved, "n/a" if nominal is None else achieved / nominal, achieved / matmul_rate,
            "n/a" if r.activation_gib is None else f"{r.activation_gib:.2f}", f"{r.estimate_gib:.2f}",
        ])
    table(["precision", "batch", "frames/s", "ms/frame", "TFLOP/s", "MFU (nominal)", "of measured matmul",
           "peak activations GiB", "estimate GiB"], rows)
    print(f"FLOPs per frame (from the config): {flops / 1e12:.3g} T; nominal dense bf16 rate of this card: "
          f"{'unknown' if nominal is None else f'{nominal} TFLOP/s'}; measured bf16 matmul: {matmul_rate:.1f} TFLOP/s. "
          "Peak activations: max_memory_allocated minus what was resident before the batch (weights).\n")


def parse_list(text: str) -> list[str]:
    return [item for item in text.split(",") if item]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", default="8,16,32,64", help="frames per forward pass, comma-separated")
    parser.add_argument("--precision", default="bf16,bf16-autocast", help="teacher precisions, comma-separated")
    parser.add_argument("--steps", type=int, default=5, help="timed batches per setting")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--compile", action="store_true", help="torch.compile the teacher's blocks (slow start)")
    parser.add_argument("--dry-run", action="store_true", help="on the CPU with the tiny teacher: checks the script")
    parser.add_argument("--teacher", choices=("vggt-1b", "pi3"), default="vggt-1b",
                        help="the released-size teacher timed (its tiny preset with --dry-run)")


def aggregator_stage(args: argparse.Namespace, device: torch.device) -> None:
    preset = {"vggt-1b": "vggt-tiny", "pi3": "pi3-tiny"}[args.teacher] if args.dry_run else args.teacher
    batches = [2] if args.dry_run else [int(b) for b in parse_list(args.batch)]
    steps, warmup = (1, 0) if args.dry_run else (args.steps, args.warmup)
    matmul_rate = matmul_tflops(device, *((256, 2) if args.dry_run else (8192, 50)))
    rates = sweep(preset, device, parse_list(args.precision), batches, steps, warmup, args.compile)
    height, width = frame_hw(preset)
    print(f"## Teacher only: {preset}, random weights, [B, 1, 3, {height}, {width}] uint8 batches, "
          f"{warmup} warm-up + {steps} timed batches\n")
    print_rates(rates, flops_per_frame(preset), device, matmul_rate, args.compile)


def cuda_or_exit(args: argparse.Namespace, script: str) -> torch.device | int:
    """The device to run on, or an exit status where a GPU is needed and there is none."""
    if args.dry_run:
        return torch.device("cpu")
    if torch.cuda.is_available():
        return torch.device("cuda")
    print(f"{script} needs a CUDA GPU (torch.cuda.is_available() is False here); run it on a GPU machine, "
          "or with --dry-run to check it on the CPU", file=sys.stderr)
    if getattr(args, "optional", False):
        print("# Stage 6: VGGT-1B on a GPU: skipped, no CUDA GPU on this machine")
        return 0
    return 2


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--optional", action="store_true", help="without a GPU, say so and exit 0 (make bench)")
    args = parser.parse_args()
    device = cuda_or_exit(args, "bench/gpu_aggregator.py")
    if isinstance(device, int):
        return device

    from _common import machine_header

    machine_header(f"Stage 6: VGGT teacher on {card_name(device)}")
    print(f"card: {card_name(device)}\n")
    aggregator_stage(args, device)
    return 0


if __name__ == "__main__":
    sys.exit(main())
