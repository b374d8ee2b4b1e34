"""UniVLA training on one GPU, and the memory plan of docs/training.md.

    python bench/gpu_train_smoke.py            # on a CUDA GPU: a ~1.1 B-parameter UniVLA, FSDP2 (1 process), bf16
    python bench/gpu_train_smoke.py --tiny     # anywhere (the CPU included): the tiny student, to prove the script
    python bench/gpu_train_smoke.py --plan     # the memory plan of univla-7b on 8 x A100-80GB (CPU, about a minute)

The smoke run builds the student with random weights (nothing is downloaded), wraps it as ``glad-train --strategy
fsdp`` does (``Parallel``: fully_shard per block, bf16 parameters and fp32 reduction on CUDA, activation
checkpointing of the LLaMA blocks unless ``--no-activation-checkpointing``), and times AdamW steps of the GLaD loss
on synthetic batches of UniVLA's sequence (BOS, 256 image tokens, 39 text and action tokens; 2048-wide targets, as
VGGT-1B's). It prints the card's name, samples/s, peak memory and MFU (model FLOPs: 6 x parameters x tokens plus
attention, the recompute not counted, against the card's nominal dense bf16 rate), and the plan's prediction of the
peak for the same run, so that a lent card checks the plan.

The plan counts parameters, gradients and AdamW's state from the real layout (built on the meta device) and takes
activation bytes from ``SavedTensorBytes``: the tensors autograd saves, measured on the CPU in bf16 at batch 1 on
scaled-down configs, by differences of depth. A LLaMA block's bytes per token are fitted on widths 256..1024 and
extrapolated to the model's (linear in the width, with head size and MLP ratio fixed); tower blocks and the rest
(embeddings, projector, alignment MLP, logits and loss) are measured at the model's own widths.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _common import machine_header, table  # noqa: E402
from gpu_aggregator import card_name, nominal_tflops, sync  # noqa: E402

if TYPE_CHECKING:  # glad_train is imported where it is used, so that --help answers at once
    from glad_train.model import GladModel
    from glad_train.train.memory import ParameterCounts

GIB = 2**30
TEACHER_DIM = 2048  # VGGT-1B's pooled features
TEXT_TOKENS = 40  # BOS + prompt + instruction + 4 action tokens + </s>: the sequence is 1 + 256 + 39 tokens
LABELLED = 5  # the action tokens and </s>
VOCAB, PAD = 32017, 32000  # LLaMA-2's tokenizer extended as UniVLA's: <PAD> and 16 <ACT_k>
# The released towers (timm ids of UniVLA's config), whose sizes the config does not spell out.
RELEASE_TOWERS = ({"embed_dim": 1024, "depth": 24, "num_heads": 16}, {"embed_dim": 1152, "depth": 27, "num_heads": 16})
# ~1.1 B parameters: UniVLA's layout with a 2048-wide, 16-block LLaMA and ViT-B-sized towers.
SMOKE_TEXT = {"hidden_size": 2048, "intermediate_size": 5504, "num_hidden_layers": 16, "num_attention_heads": 16,
              "num_key_value_heads": 16}
SMOKE_TOWERS = ({"embed_dim": 768, "depth": 12, "num_heads": 12}, {"embed_dim": 768, "depth": 12, "num_heads": 12})
FIT_WIDTHS = (256, 512, 1024)  # LLaMA widths measured when the model's is wider
PLAN_GPUS, PLAN_BATCH, PLAN_GPU_BYTES = 8, 32, 80 * GIB  # UniVLA's pretraining: 8 x A100-80GB, 32 per GPU


@dataclass(frozen=True)
class Layout:
    """A UniVLA: its LLaMA sizes (``LLAMA2_7B_TEXT``'s fields) and its two towers' sizes."""

    text: dict[str, Any]
    towers: tuple[dict[str, int], dict[str, int]]
    vocab: int = VOCAB
    pad: int = PAD
    teacher_dim: int = TEACHER_DIM

    def config(self, layers: int | None = None, depths: tuple[int, int] | None = None) -> dict[str, Any]:
        from glad_train.model import LLAMA2_7B_TEXT, univla_config

        text = LLAMA2_7B_TEXT | self.text | ({} if layers is None else {"num_hidden_layers": layers})
        towers = [tower | ({} if depths is None else {"depth": depth})
                  for tower, depth in zip(self.towers, depths or (None, None), strict=True)]
        return univla_config(self.vocab, self.pad, text, towers)

    @property
    def hidden(self) -> int:
        return self.config()["text_config"]["hidden_size"]

    @property
    def layers(self) -> int:
        return self.config()["text_config"]["num_hidden_layers"]


def _model(config: dict[str, Any], teacher_dim: int, device: torch.device | str = "cpu") -> GladModel:
    from glad_train.model import GladModel, build_univla

    with torch.device(device):
        return GladModel(build_univla(config), teacher_dim)


def synthetic_batch(batch: int, tokens: int, teacher_dim: int) -> dict[str, torch.Tensor]:
    """A batch of UniVLA's sequence: random frames and text ids, labels on the last ``LABELLED`` tokens."""
    generator = torch.Generator().manual_seed(0)
    ids = torch.randint(3, 259, (batch, tokens), generator=generator)
    ids[:, 0] = 1  # BOS
    labels = torch.full_like(ids, -100)
    labels[:, -LABELLED:] = ids[:, -LABELLED:]
    return {"pixels": torch.randint(0, 256, (batch, 3, 224, 224), dtype=torch.uint8, generator=generator),
            "input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": labels,
            "targets": torch.randn(batch, 256, teacher_dim, generator=generator).to(torch.float16)}


def saved_bytes(config: dict[str, Any], teacher_dim: int) -> int:
    """Bytes autograd keeps from one bf16 forward of the model ``config`` describes, at batch 1, on the CPU."""
    from glad_train.train.memory import SavedTensorBytes

    torch.manual_seed(0)
    model = _model(config, teacher_dim).to(torch.bfloat16).train()
    with SavedTensorBytes(model) as saved:
        model(**synthetic_batch(1, TEXT_TOKENS, teacher_dim))
    return saved.bytes


@dataclass(frozen=True)
class Activations:
    """What a training step keeps for its backward, per sample, from the measurements."""

    layer_per_token: float  # a LLaMA block, without checkpointing
    towers: float  # every tower block that runs (all but each tower's last)
    rest: float  # embeddings, projector, alignment MLP, final norm, logits and loss
    hidden: int
    layers: int
    tokens: int  # the LLM's sequence: 1 + 256 + TEXT_TOKENS - 1

    def bytes(self, batch: int, checkpointed: bool) -> float:
        """With checkpointing a block keeps its input (bf16: 2 bytes per channel), and one block at a time holds
        all of its activations again, during its recompute."""
        per_token = self.layer_per_token + 2 * self.hidden * self.layers if checkpointed \
            else self.layer_per_token * self.layers
        return batch * (per_token * self.tokens + self.towers + self.rest)


SMALL_TOWER = {"embed_dim": 64, "depth": 2, "num_heads": 1}


def _block_per_token(layout: Layout, width: int, tokens: int, blocks: int = 2) -> float:
    """A LLaMA block's bytes per token at ``width`` (the model's head size and MLP ratio): ``1 + blocks`` blocks
    less 1, over ``blocks``."""
    text = layout.config()["text_config"]
    heads = max(1, text["num_attention_heads"] * width // text["hidden_size"])
    narrow = Layout(layout.text | {"hidden_size": width, "num_attention_heads": heads, "num_key_value_heads": heads,
                                   "intermediate_size": round(text["intermediate_size"] * width / text["hidden_size"])},
                    (SMALL_TOWER, SMALL_TOWER), layout.vocab, layout.pad, layout.teacher_dim)
    more, one = (saved_bytes(narrow.config(layers=n), layout.teacher_dim) for n in (1 + blocks, 1))
    return (more - one) / blocks / tokens


def _layer_per_token(layout: Layout, tokens: int) -> tuple[float, list[tuple[int, float]], str]:
    """A LLaMA block's bytes per token: measured at the model's width, or, for a model wider than ``FIT_WIDTHS``,
    fitted on them and extrapolated linearly."""
    hidden = layout.hidden
    if hidden <= max(FIT_WIDTHS):
        value = _block_per_token(layout, hidden, tokens)
        return value, [(hidden, value)], "measured"
    points = [(width, _block_per_token(layout, width, tokens)) for width in FIT_WIDTHS]
    slope, intercept = np.polyfit([w for w, _ in points], [b for _, b in points], 1)
    return float(slope * hidden + intercept), points, f"extrapolated: {slope:.4f} x width + {intercept:.1f}"


def _tower_blocks(layout: Layout) -> list[float]:
    """Each tower's bytes per image per block that runs: depth 3 less depth 2 (the last block never runs), the
    other tower small, at the tower's own width."""
    blocks = []
    for index, tower in enumerate(layout.towers):
        towers = tuple(tower if i == index else SMALL_TOWER for i in range(2))
        alone = Layout(layout.text | {"num_hidden_layers": 1}, towers, layout.vocab, layout.pad, layout.teacher_dim)
        deeper = (3, 2) if index == 0 else (2, 3)
        blocks.append(saved_bytes(alone.config(depths=deeper), layout.teacher_dim)
                      - saved_bytes(alone.config(depths=(2, 2)), layout.teacher_dim))
    return blocks


def measure(layout: Layout, report: bool = True) -> Activations:
    """``layout``'s activations from CPU measurements (printed with ``report``)."""
    from glad_train.model import IMAGE_START, PATCH_GRID

    tokens = IMAGE_START + PATCH_GRID[0] * PATCH_GRID[1] + TEXT_TOKENS - 1
    layer, points, how = _layer_per_token(layout, tokens)
    blocks = _tower_blocks(layout)
    # The rest, at the model's widths: a model of one LLaMA block and one running block per tower, less those.
    rest = saved_bytes(layout.config(layers=1, depths=(2, 2)), layout.teacher_dim) - layer * tokens - sum(blocks)
    towers = sum(block * (tower["depth"] - 1) for block, tower in zip(blocks, layout.towers, strict=True))
    if report:
        print(f"LLaMA block, bytes per token (bf16, batch 1, {tokens} tokens):")
        table(["width", "bytes / token", "per channel"], [[w, f"{b:,.0f}", f"{b / w:.4f}"] for w, b in points])
        print(f"width {layout.hidden}: {layer:,.0f} bytes per token per block ({how})")
        if len(points) > 1:  # one block at full width fits on the CPU at batch 1: a check of the extrapolation
            print(f"  check, one block measured at width {layout.hidden}: "
                  f"{_block_per_token(layout, layout.hidden, tokens, blocks=1):,.0f} bytes per token")
        for tower, block in zip(layout.towers, blocks, strict=True):
            print(f"tower {tower['embed_dim']}-wide: {block / 2**20:.2f} MiB per image per block, "
                  f"{tower['depth'] - 1} blocks run")
        print(f"the rest (embeddings, projector, alignment MLP, logits, loss): {rest / 2**20:.1f} MiB per sample\n")
    return Activations(layer, towers, rest, layout.hidden, layout.layers, tokens)


def counts(layout: Layout) -> ParameterCounts:
    """The parameters of ``layout`` as FSDP holds them, counted on the meta device."""
    from glad_train.train.memory import parameter_counts

    return parameter_counts(_model(layout.config(), layout.teacher_dim, "meta"))


# ── the plan ───────────────────────────────────────────────────────────────────────────────────────────────────
def plan() -> None:
    from glad_train.model import LLAMA2_7B_TEXT
    from glad_train.train.memory import fsdp_memory

    machine_header("Memory plan: univla-7b, FSDP over 8 GPUs, bf16, 32 samples per GPU")
    layout = Layout(LLAMA2_7B_TEXT, RELEASE_TOWERS)
    held = counts(layout)
    student = sum(p.numel() for p in _model(layout.config(), layout.teacher_dim, "meta").student.parameters())
    print(f"parameters: {held.total:,}: the student's {student:,} and the alignment MLP's {held.total - student:,} "
          f"(to {TEACHER_DIM}-wide targets); {held.trainable:,} trainable; root unit {held.root:,}, largest block "
          f"{held.largest_unit:,}\n")
    activations = measure(layout)
    rows = []
    for checkpointed in (True, False):
        step = fsdp_memory(held, PLAN_GPUS, int(activations.bytes(PLAN_BATCH, checkpointed)))
        rows.append([f"fsdp x {PLAN_GPUS}, activation checkpointing {'on' if checkpointed else 'off'}",
                     step.sharded / GIB, step.gathered / GIB, step.activations / GIB, step.total / GIB,
                     f"{step.total / PLAN_GPU_BYTES:.0%}"])
    ddp = fsdp_memory(held, 1, int(activations.bytes(PLAN_BATCH, True)))
    rows.append(["ddp (a replica per GPU), checkpointing on", ddp.sharded / GIB, 0.0, ddp.activations / GIB,
                 (ddp.sharded + ddp.activations) / GIB, f"{(ddp.sharded + ddp.activations) / PLAN_GPU_BYTES:.0%}"])
    table(["per GPU", "params + grads + AdamW (GiB)", "gathered units (GiB)", "activations (GiB)", "total (GiB)",
           "of 80 GiB"], rows)
    per_sample = activations.bytes(1, True)
    logits_grad = 6 * PLAN_BATCH * activations.tokens * layout.config()["text_config"]["vocab_size"]
    print(f"activations per sample with checkpointing: {per_sample / 2**20:,.0f} MiB (LLaMA blocks' inputs "
          f"{2 * activations.hidden * activations.layers * activations.tokens / 2**20:.0f}, one block's recompute "
          f"{activations.layer_per_token * activations.tokens / 2**20:.0f}, towers {activations.towers / 2**20:.0f}, "
          f"rest {activations.rest / 2**20:.0f}); not counted: the CUDA context, NCCL's buffers, the allocator's "
          f"fragmentation, the logits' gradient at the start of the backward ({logits_grad / GIB:.1f} GiB: fp32 and "
          "bf16, 6 bytes per logit)")


# ── the smoke run ──────────────────────────────────────────────────────────────────────────────────────────────
def model_flops(layout: Layout, tokens: int) -> float:
    """Model FLOPs of one sample's forward and backward: 6 x parameters that run x their tokens, plus attention
    (12 x blocks x width x tokens^2, causal attention counted whole, as PaLM's MFU does)."""
    model = _model(layout.config(), layout.teacher_dim, "meta")
    backbone = model.student.vision_backbone
    towers = (backbone.featurizer, backbone.fused_featurizer)
    vision = sum(p.numel() for tower in towers for block in tower.blocks[:-1] for p in block.parameters())
    lm = model.student.language_model
    llm = sum(p.numel() for p in lm.parameters()) - lm.get_input_embeddings().weight.numel()  # a lookup, no matmul
    patches = [tower.patch_embed.num_patches + tower.num_prefix_tokens for tower in towers]
    attention = 12 * layout.layers * layout.hidden * tokens**2 + sum(
        12 * (len(tower.blocks) - 1) * tower.embed_dim * n**2 for tower, n in zip(towers, patches, strict=True))
    return 6 * (llm * tokens + vision * patches[0]) + attention


def smoke(layout: Layout, batch: int, steps: int, warmup: int, checkpointed: bool, device: torch.device) -> None:
    from glad_train.model import IMAGE_START, PATCH_GRID
    from glad_train.train.distributed import close_distributed, init_distributed
    from glad_train.train.memory import fsdp_memory
    from glad_train.train.parallel import Parallel

    name = card_name(device)
    machine_header(f"Training smoke run on {name}")
    held = counts(layout)
    tokens = IMAGE_START + PATCH_GRID[0] * PATCH_GRID[1] + TEXT_TOKENS - 1
    env = init_distributed(device.type, group=True)
    try:
        bf16 = device.type == "cuda"
        torch.manual_seed(0)
        model = _model(layout.config(), layout.teacher_dim, device)  # built where it runs: no host copy
        parallel = Parallel.create("fsdp", env)
        parallel.prepare(model, bf16=bf16, activation_checkpointing=checkpointed)
        trainable = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(trainable, lr=1e-5, fused=bf16)
        data = {k: v.to(device) for k, v in synthetic_batch(batch, TEXT_TOKENS, layout.teacher_dim).items()}
        seconds = []
        for step in range(warmup + steps):
            began = time.perf_counter()
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                out = model(**data)
            out.loss.backward()
            parallel.clip_grad_norm(trainable, 1.0)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            sync(device)
            if step >= warmup:
                seconds.append(time.perf_counter() - began)
    finally:
        close_distributed(env)
    per_step = float(np.median(seconds))
    samples_per_s = batch / per_step
    flops = model_flops(layout, tokens) * samples_per_s
    peak_rate = nominal_tflops(name)
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None
    predicted = fsdp_memory(held, 1, int(measure(layout, report=False).bytes(batch, checkpointed)),
                            compute_bytes=2 if bf16 else 4)
    print(f"student: {held.total / 1e6:,.1f} M parameters ({layout.layers} LLaMA blocks of {layout.hidden}), batch "
          f"{batch} x {tokens} tokens, activation checkpointing {'on' if checkpointed else 'off'}, "
          f"{'bf16' if bf16 else 'fp32'}; median of {steps} steps after {warmup}\n")
    table(["card", "samples/s", "step (ms)", "model TFLOP/s", "MFU", "peak allocated (GiB)", "plan (GiB)"], [[
        name, samples_per_s, 1000 * per_step, flops / 1e12,
        f"{flops / 1e12 / peak_rate:.1%}" if peak_rate else "n/a (rate of this card unknown)",
        peak / GIB if peak is not None else "n/a (CPU)", predicted.total / GIB]])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plan", action="store_true", help="print the memory plan of univla-7b (CPU)")
    parser.add_argument("--tiny", action="store_true", help="the tiny student, anywhere")
    parser.add_argument("--batch-size", type=int, default=None, help="samples per step (default: 16; tiny: 2)")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--no-activation-checkpointing", dest="checkpointed", action="store_false")
    args = parser.parse_args()
    if args.plan:
        plan()
        return 0
    from glad_train.model import TINY_TEXT, TINY_TOWERS

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "cpu" and not args.tiny:
        print("no CUDA device here, so no GPU numbers; --tiny runs the same code on the CPU")
        return 0
    layout = Layout(TINY_TEXT, TINY_TOWERS, vocab=532, pad=515, teacher_dim=128) if args.tiny \
        else Layout(SMOKE_TEXT, SMOKE_TOWERS)
    smoke(layout, args.batch_size or (2 if args.tiny else 16), args.steps, args.warmup, args.checkpointed, device)
    return 0


if __name__ == "__main__":
    sys.exit(main())
