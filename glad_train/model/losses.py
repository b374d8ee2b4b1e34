"""The GLaD objective: L = CE(action tokens, </s>) + λ · D(MLP(hidden_states[k] at the image tokens), teacher).

``CE`` is UniVLA's own loss: its forward with ``labels`` (``IGNORE_INDEX`` but on the action tokens and ``</s>``).
``hidden_states[k]`` follows transformers' convention: entry 0 is the LLM's input embeddings, entry ``k`` the output
of LLaMA block ``k``, the last entry taken after the final RMSNorm. The default ``k`` is the last, the states
UniVLA's own action decoder reads (``hidden_states[-1]``); the paper's ablation aligns block 24 of 32. Those states
are read at the Np image positions (1..Np, right after BOS); the alignment MLP (2 layers) maps them to the teacher's
width; ``D`` is the mean squared error or 1 - cosine similarity, per patch.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from glad_train.constants import IGNORE_INDEX
from glad_train.errors import ConfigError
from glad_train.model.preprocess import pixel_values
from glad_train.model.univla import UniVLA

__all__ = ["AlignmentHead", "EarlyFusion", "GladModel", "GladOutput", "ObjectiveTerms", "distill_loss", "term"]


class AlignmentHead(nn.Module):
    """Linear → GELU → Linear, from the LM's width to the teacher's."""

    def __init__(self, llm_dim: int, hidden_dim: int, teacher_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(llm_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, teacher_dim))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.net(states)


def distill_loss(aligned: torch.Tensor, target: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """Mean over batch, patches (and channels, for MSE) of the distance between ``[B, Np, D]`` tensors."""
    aligned, target = aligned.float(), target.float()
    if kind == "mse":
        return F.mse_loss(aligned, target)
    if kind == "cosine":
        return (1.0 - F.cosine_similarity(aligned, target, dim=-1)).mean()
    raise ValueError(f"unknown distill loss {kind!r}")


def term(loss: bool, **default: Any) -> Any:
    """A field of an objective's output: a term reported by its name, ``loss`` if it is one to plot; ``default``
    (``default=None``): a term an objective may not have, not reported when ``None``."""
    return field(metadata={"loss": loss}, **default)


class ObjectiveTerms:
    """What an objective's output dataclass (its ``term`` fields) gives the trainer."""

    def terms(self) -> dict[str, torch.Tensor]:
        return {f.name: value for f in fields(self) if (value := getattr(self, f.name)) is not None}

    @classmethod
    def loss_terms(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls) if f.metadata["loss"])


@dataclass
class GladOutput(ObjectiveTerms):
    """The objective's terms, named here once: the trainer reports, logs and plots each of them by these names."""

    loss: torch.Tensor = term(loss=True)  # what is minimised: action_ce + λ·distill
    action_ce: torch.Tensor = term(loss=True)
    distill: torch.Tensor = term(loss=True)
    action_accuracy: torch.Tensor = term(loss=False)  # of the labelled tokens (the action tokens and </s>), greedy


class EarlyFusion(nn.Module):
    """The paper's "weighted fusion" ablation, as defined here (the paper gives no more): the alignment head reads
    the towers' fused patch features ``v`` (the projector's input), its output ``a = MLP(v)`` is what is distilled
    toward the teacher, and the projector reads ``v + w · P(a)``: ``P`` a linear map back to the towers' width and
    ``w`` a learned scalar, 0 at the start, so training starts from the unchanged student."""

    def __init__(self, vision_dim: int, teacher_dim: int) -> None:
        super().__init__()
        self.align = AlignmentHead(vision_dim, vision_dim, teacher_dim)
        self.back = nn.Linear(teacher_dim, vision_dim)
        self.weight = nn.Parameter(torch.zeros(1))  # one value; not 0-dim, which FSDP2 cannot shard

    def forward(self, patches: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the projector's input, the aligned features)."""
        aligned = self.align(patches)
        return patches + self.weight * self.back(aligned).to(patches.dtype), aligned


class GladModel(nn.Module):
    """The UniVLA student and the alignment head as one module: what DDP wraps, or FSDP shards (the root unit).

    ``align_layer``: ``k`` of ``hidden_states[k]``, in 1..(LLaMA blocks); ``None``: the last, after the final norm.
    ``fusion``: ``late`` (GLaD: the head reads the LLM's states at the image tokens) or ``early`` (``EarlyFusion``:
    the head reads the projector's input, and feeds back into it).
    """

    def __init__(self, student: UniVLA, teacher_dim: int, align_layer: int | None = None,
                 distill_weight: float = 1.0, distill_kind: str = "mse", fusion: str = "late") -> None:
        super().__init__()
        blocks = student.language_model.config.num_hidden_layers
        self.align_layer = blocks if align_layer is None else align_layer
        if not 1 <= self.align_layer <= blocks:
            raise ConfigError(f"--align-layer must be in 1..{blocks} (the student's LLaMA blocks), got {align_layer}")
        if fusion == "early" and align_layer is not None:
            raise ConfigError("--align-layer picks an LLM layer to align: early fusion aligns before the LLM")
        self.student = student
        width = student.language_model.config.hidden_size
        if fusion == "late":
            self.align = AlignmentHead(width, width, teacher_dim)
        elif fusion == "early":
            self.fusion = EarlyFusion(student.vision_backbone.embed_dim, teacher_dim)
        else:
            raise ConfigError(f"--fusion must be late or early, got {fusion!r}")
        self.fusion_kind = fusion
        self.distill_weight = distill_weight
        self.distill_kind = distill_kind

    def forward(self, pixels: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                labels: torch.Tensor, targets: torch.Tensor) -> GladOutput:
        """``pixels``: uint8 ``[B, 3, 224, 224]``; the rest as ``Collate`` makes them; ``targets`` ``[B, Np, D]``."""
        if self.fusion_kind == "early":
            patches, aligned = self.fusion(self.student.patch_features(pixel_values(pixels)))
            out = self.student(input_ids=input_ids, attention_mask=attention_mask, patches=patches, labels=labels)
        else:
            out = self.student(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values(pixels),
                               labels=labels, output_hidden_states=True)
            aligned = self.align(out.hidden_states[self.align_layer][:, self.student.image_positions])
        distill = distill_loss(aligned, targets, self.distill_kind)
        # The image tokens sit between BOS and input token 1, so input token p >= 1 is predicted at Np + p - 1.
        predicted = out.logits[:, self.student.num_patches : -1].argmax(-1)
        shifted = labels[:, 1:]
        labelled = shifted != IGNORE_INDEX
        accuracy = (predicted == shifted)[labelled].float().mean()
        return GladOutput(
            loss=out.loss + self.distill_weight * distill,
            action_ce=out.loss,
            distill=distill,
            action_accuracy=accuracy.detach(),
        )
