"""The three geometry teachers per 256×256 frame (issue 34): FLOPs counted from their released configs, and
(``--measure``) frames/s on this CPU at their real sizes with random weights, fp32.

Each teacher sees the frame as its own preprocessing makes it: VGGT-1B crops to 518×518 (37×37 patches of 14 px),
Pi3 resizes to 504×504 (36×36), VGGT-Ω resizes to its checkpoint's resolution, 256×256 (16×16 patches of 16 px:
the student's own grid) or 512×512 (32×32). One frame per forward pass (window 1, the target of GLaD's
pretraining), run up to the last block (what the default target reads). FLOPs are 2 × the multiply-adds of every
matmul and attention product (``bench/_common.py``'s count: the patch convolution included, norms, RoPE and
softmax not; ``torch.utils.flop_counter`` counts the same forward pass on the meta device as a check).
VGGT-Ω's five register-attention blocks attend over its 17 camera and register tokens only.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import _block_flops, machine_header, pi3_flops_per_frame, table, vggt_flops_per_frame  # noqa: E402

from featcache.teachers.vggt_omega.config import DinoV3Config, VGGTOmegaConfig  # noqa: E402


def vggt_omega_flops_per_frame(config: VGGTOmegaConfig, frame_hw: tuple[int, int]) -> float:
    """VGGT-Ω's trunk on one ``frame_hw`` frame (window 1): the DINOv3 patch embed over cls, storage and patch
    tokens, every frame block over camera, register and patch tokens, every inter-frame block over them too
    (global attention) or over the 17 camera and register tokens alone (register attention)."""
    vit = config.patch_embed
    patches = (frame_hw[0] // config.patch_size) * (frame_hw[1] // config.patch_size)
    tokens = patches + config.patch_start_idx
    conv = 2 * patches * 3 * config.patch_size**2 * vit.embed_dim
    embed = vit.depth * _block_flops(vit.embed_dim, vit.mlp_ratio, patches + vit.prefix_tokens)
    frame = config.depth * _block_flops(config.embed_dim, config.mlp_ratio, tokens)
    registers = len(config.register_attention_block_indices)
    inter = (config.depth - registers) * _block_flops(config.embed_dim, config.mlp_ratio, tokens)
    inter += registers * _block_flops(config.embed_dim, config.mlp_ratio, config.patch_start_idx)
    return conv + embed + frame + inter


class Candidate:
    """One teacher at one input size: its FLOPs, and how to build it and make its input from a uint8 frame."""

    def __init__(self, name: str, flops: float, build: Callable[[], torch.nn.Module],
                 prepare: Callable[[np.ndarray], torch.Tensor]) -> None:  # fmt: skip
        self.name, self.flops, self.build, self.prepare = name, flops, build, prepare


def candidates(tiny: bool) -> Iterator[Candidate]:
    from featcache.teachers.pi3.config import PRESETS as PI3_PRESETS
    from featcache.teachers.pi3.preprocess import preprocess_frame as pi3_preprocess
    from featcache.teachers.pi3.weights import random_pi3
    from featcache.teachers.vggt.config import PRESETS as VGGT_PRESETS
    from featcache.teachers.vggt.preprocess import preprocess_frame as vggt_preprocess
    from featcache.teachers.vggt.weights import random_aggregator
    from featcache.teachers.vggt_omega.preprocess import preprocess as omega_preprocess
    from featcache.teachers.vggt_omega.weights import random_vggt_omega

    vggt = VGGT_PRESETS["vggt-tiny" if tiny else "vggt-1b"]
    pi3 = PI3_PRESETS["pi3-tiny" if tiny else "pi3"]
    omega = VGGTOmegaConfig()
    if tiny:
        omega = VGGTOmegaConfig(embed_dim=64, depth=2, num_heads=4, register_attention_block_indices=(1,),
                                cached_layer_indices=(1,), patch_embed=DinoV3Config(embed_dim=64, num_heads=2))
    yield Candidate("vggt-1b" + "-tiny" * tiny, vggt_flops_per_frame(vggt), lambda: random_aggregator(vggt),
                    vggt_preprocess)  # fmt: skip
    yield Candidate("pi3" + "-tiny" * tiny, pi3_flops_per_frame(pi3), lambda: random_pi3(pi3), pi3_preprocess)
    for resolution in (256, 512):
        yield Candidate(f"vggt-omega-{resolution}" + "-tiny" * tiny,
                        vggt_omega_flops_per_frame(omega, (resolution, resolution)), lambda: random_vggt_omega(omega),
                        lambda frame, r=resolution: omega_preprocess(frame, r, "balanced"))  # fmt: skip


def counted_flops(build: Callable[[], torch.nn.Module], images: torch.Tensor) -> float:
    """What ``torch.utils.flop_counter`` counts for the same forward pass, on the meta device (shapes only: no
    weights allocated, nothing computed): a check of the analytic count."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        model = build()
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model.layer_output(images.to("meta"), -1)
    return counter.get_total_flops()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--measure", action="store_true", help="also time each teacher on this CPU (minutes)")
    parser.add_argument("--repeats", type=int, default=2, help="timed forward passes per teacher, after a warm-up")
    parser.add_argument("--tiny", action="store_true", help="tiny configs: checks the script in seconds")
    args = parser.parse_args()
    machine_header("The geometry teachers per 256x256 frame (random weights, fp32)")
    frame = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    rows = []
    for teacher in candidates(args.tiny):
        images = teacher.prepare(frame)[None, None]  # [1, 1, 3, H, W]
        row = [teacher.name, "x".join(map(str, images.shape[-2:])), f"{teacher.flops / 1e12:.4g}",
               f"{counted_flops(teacher.build, images) / 1e12:.4g}"]
        if args.measure:
            began = time.perf_counter()
            model = teacher.build()
            built = time.perf_counter() - began
            params = sum(p.numel() for p in model.parameters())
            with torch.inference_mode():
                model.layer_output(images, -1)  # warm-up: allocator, kernels
                began, cpu_began = time.perf_counter(), time.process_time()
                for _ in range(args.repeats):
                    model.layer_output(images, -1)
                seconds = (time.perf_counter() - began) / args.repeats
                cpu_seconds = (time.process_time() - cpu_began) / args.repeats
            row += [f"{params / 1e6:,.0f} M", f"{built:.0f} s", 1 / seconds, f"{seconds:.2f}", f"{cpu_seconds:.1f}",
                    teacher.flops / seconds / 1e9, teacher.flops / cpu_seconds / 1e9]  # fmt: skip
            del model
            print(f"{teacher.name}: {seconds:.2f} s/frame, {cpu_seconds:.1f} CPU s/frame", file=sys.stderr, flush=True)
        rows.append(row)
    header = ["teacher", "input", "TFLOP/frame", "torch's count"]
    if args.measure:
        # CPU seconds (all threads) as well as wall-clock ones: on a shared machine the wall clock measures the load.
        header += ["trunk parameters", "built in", "frames/s", "s/frame", "CPU s/frame", "GFLOP/s", "GFLOP/CPU s"]
        print(f"one 256x256 frame per forward pass, {args.repeats} timed after one warm-up, "
              f"{torch.get_num_threads()} threads\n")  # fmt: skip
    table(header, rows)


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(took {time.perf_counter() - started:.0f} s)")
