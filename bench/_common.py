"""Shared helpers of the benchmark scripts: the machine, cached sample data, interleaved timing, tables.

Everything is written under ``bench-output/`` (git-ignored; ``BENCH_DIR`` overrides it) and nothing is downloaded.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path

BENCH_DIR = Path(os.environ.get("BENCH_DIR", Path(__file__).resolve().parent.parent / "bench-output"))
CAMERA = "observation.images.top"


# ── the machine ──────────────────────────────────────────────────────────────────────────────────────────────
def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown CPU"


def load_average() -> float:
    return os.getloadavg()[0]


def machine_header(title: str) -> None:
    import torch
    import zarr

    print(f"# {title}")
    print(f"date {datetime.now(UTC).isoformat(timespec='seconds')}  |  {cpu_model()}, {os.cpu_count()} cores  |  "
          f"python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
          f"zarr {zarr.__version__}  |  load average {load_average():.2f} at start (1-minute; under make bench it "
          "includes the previous stage's own processes)")
    sys.stdout.flush()


# ── sample data, written once and reused ─────────────────────────────────────────────────────────────────────
@contextlib.contextmanager
def quiet_fd2() -> Iterator[None]:
    """Silence the video encoder's banner (written by C code straight to file descriptor 2)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def sample_dataset(name: str, lengths: Sequence[int], image_size: tuple[int, int] = (256, 256),
                   vcodec: str | None = None, storage: str = "video") -> Path:
    """A procedural LeRobot v3.0 dataset with one camera (``storage``: video or image), made once under
    ``BENCH_DIR/data``."""
    from featcache.sample import write_sample_dataset

    root = BENCH_DIR / "data" / name
    wanted = {"lengths": list(lengths), "image_size": list(image_size), "vcodec": vcodec, "camera": CAMERA,
              "storage": storage}
    marker = root.parent / f"{name}.json"
    if root.is_dir() and marker.is_file() and json.loads(marker.read_text()) == wanted:
        return root
    shutil.rmtree(root, ignore_errors=True)
    marker.unlink(missing_ok=True)
    root.parent.mkdir(parents=True, exist_ok=True)
    with quiet_fd2():
        write_sample_dataset(root, lengths=list(lengths), cameras={CAMERA: storage}, image_size=image_size,
                             seed=0, vcodec=vcodec)
    marker.write_text(json.dumps(wanted))
    return root


def teacher_config_file(name: str, config: dict) -> Path:
    path = BENCH_DIR / "teachers" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config, indent=2))
    return path


# ── timing ──────────────────────────────────────────────────────────────────────────────────────────────────
class Timed:
    """Wall and CPU seconds (all threads of this process) of a block."""

    def __enter__(self) -> Timed:
        self.wall0, self.cpu0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.wall0
        self.cpu = time.process_time() - self.cpu0


def interleaved(runs: dict[str, Callable[[], object]], rounds: int) -> dict[str, list[float]]:
    """Run each function once per round, alternating the order every round (ABBA...), and return wall seconds."""
    names = list(runs)
    seconds: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            began = time.perf_counter()
            runs[name]()
            seconds[name].append(time.perf_counter() - began)
    return seconds


def best(values: Sequence[float]) -> float:
    return min(values)


def median(values: Sequence[float]) -> float:
    return statistics.median(values)


# ── output ──────────────────────────────────────────────────────────────────────────────────────────────────
def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    """A Markdown table, so the output pastes straight into docs/benchmarks.md."""
    cells = [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in cells:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(row, widths)) + " |")
    print()
    sys.stdout.flush()


def _fmt(value: object) -> str:
    if isinstance(value, float):
        if value == 0:
            return "0"
        if abs(value) >= 100:
            return f"{value:,.0f}"
        if abs(value) >= 10:
            return f"{value:.1f}"
        return f"{value:.3g}" if abs(value) < 1 else f"{value:.2f}"
    return str(value)


def verdict(value: float, target: float, higher_is_better: bool) -> str:
    ok = value >= target if higher_is_better else value <= target
    sign = ">=" if higher_is_better else "<="
    return f"{'met' if ok else 'MISSED'} (target {sign} {target:g})"


# The teacher of stages 1 and 5: VGGT's architecture (DINOv2 patch embedding, frame/global blocks, RoPE, QK norm)
# at a width and depth that cost ≈ 50–100 ms per 518x518 frame on this 2-core CPU, so that it dominates; random
# weights. Targets are [256, 384] per frame.
BENCH_TEACHER = {
    "img_size": 518, "patch_size": 14, "embed_dim": 192, "depth": 2, "num_heads": 3, "mlp_ratio": 4.0,
    "num_register_tokens": 4, "rope_freq": 100, "qk_norm": True,
    "patch_embed": {"embed_dim": 192, "depth": 2, "num_heads": 3, "mlp_ratio": 4.0},
}


def bench_teacher_spec(grid: tuple[int, int] = (16, 16)):
    from featcache.teachers.registry import resolve_teacher

    return resolve_teacher(config=teacher_config_file("vggt-bench", BENCH_TEACHER), random_init=True, grid=grid)


def _block_flops(d: float, ratio: float, n: int) -> float:
    """Forward FLOPs of one pre-norm transformer block over ``n`` tokens of width ``d``."""
    linear = 2 * n * (4 * d * d + 2 * d * d * ratio)  # qkv + proj + 2 MLP matmuls
    attention = 2 * 2 * n * n * d  # q k^T and attention x v
    return linear + attention


def vggt_flops_per_frame(config, tokens: int | None = None) -> float:
    """Forward FLOPs of the aggregator for one frame (window 1): 2 x multiply-adds of every block's matmuls and
    attention (patch embedding ViT + frame blocks + global blocks); the patch convolution is included, norms and
    RoPE are not. For 518x518: 37x37 patches + 5 special tokens (the ViT has 1 + 4 + 1369)."""
    patches = (config.img_size // config.patch_size) ** 2
    n = tokens or patches + config.patch_start_idx
    pe = config.patch_embed
    conv = 2 * patches * 3 * config.patch_size**2 * pe.embed_dim
    vit = pe.depth * _block_flops(pe.embed_dim, pe.mlp_ratio, patches + 1 + config.num_register_tokens)
    return conv + vit + 2 * config.depth * _block_flops(config.embed_dim, config.mlp_ratio, n)


def pi3_flops_per_frame(config, frame_hw: tuple[int, int] = (504, 504)) -> float:
    """The same count for Pi3's trunk on one ``frame_hw`` frame (256x256 frames become 504x504): the encoder ViT,
    then every decoder block over the patches and the 5 register tokens."""
    enc, dec = config.encoder, config.decoder
    patches = (frame_hw[0] // enc.patch_size) * (frame_hw[1] // enc.patch_size)
    conv = 2 * patches * 3 * enc.patch_size**2 * enc.embed_dim
    vit = enc.depth * _block_flops(enc.embed_dim, enc.mlp_ratio, patches + 1 + enc.num_register_tokens)
    return conv + vit + dec.depth * _block_flops(dec.embed_dim, dec.mlp_ratio, patches + dec.num_register_tokens)


def training_step(model, optimizer, keys: Sequence[str]) -> Callable[[dict, object], None]:
    """One optimiser step of ``model`` (an objective returning ``.loss``) on a batch's ``keys`` and given targets:
    forward, backward, clip to 1.0, AdamW, as glad_train's loop does."""
    import torch

    def step(batch: dict, targets) -> None:
        out = model(**{k: batch[k] for k in keys}, targets=targets)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    return step
