"""The memory plan's parts: saved-tensor bytes as autograd keeps them, UniVLA-7B's parameters as FSDP holds them."""

from __future__ import annotations

import torch
from torch import nn

from glad_train.model import GladModel, build_univla, univla_config
from glad_train.train.memory import SavedTensorBytes, fsdp_memory, parameter_counts

UNIVLA_7B_PARAMETERS = 7_541_237_184
LLAMA2_7B_BLOCK = 4 * 4096**2 + 3 * 4096 * 11008 + 2 * 4096


def test_saved_tensor_bytes_counts_activations_once_and_not_the_parameters():
    layer = nn.Linear(4, 8)
    x = torch.randn(2, 4, requires_grad=True)
    with SavedTensorBytes(layer) as saved:
        hidden = layer(x)
        out = (hidden.relu() * hidden).sum()  # hidden is saved by the product; relu's output too
    # Linear saves x (32 bytes; its weight is a parameter), the product its two inputs: hidden and relu's output.
    assert saved.bytes == 2 * 4 * 4 + 2 * (2 * 8 * 4)
    out.backward()


def test_univla_7b_as_fsdp_holds_it():
    with torch.device("meta"):
        model = GladModel(build_univla(univla_config(32017, 32000)), teacher_dim=2048)
    counts = parameter_counts(model)
    alignment = sum(p.numel() for p in model.align.parameters())
    assert counts.total == UNIVLA_7B_PARAMETERS + alignment
    assert counts.largest_unit == LLAMA2_7B_BLOCK
    # The towers' last blocks, final norms and SigLIP's pooling head never run and are frozen.
    assert 0 < counts.total - counts.trainable < 50_000_000
    step = fsdp_memory(counts, shards=8, activations=0)
    assert step.sharded == (4 * counts.total + 12 * counts.trainable) // 8
    assert step.total == step.sharded + step.gathered
