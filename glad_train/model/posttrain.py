"""UniVLA's post-training objective, with GLaD's alignment term: the action decoder's L1 on the normalised action
chunk plus the VLA's cross-entropy on the four target ``<ACT_k>`` tokens and ``</s>`` (1:1, as UniVLA's
``Wrapped_Model``), plus λ · the pretraining objective's alignment of the image tokens to the cached teacher
features (``glad_train.model.losses``).

The decoder reads the last layer's hidden states (after the final norm) as UniVLA's does: ``visual_states`` are
positions ``0..Np-1`` of the multimodal sequence (BOS and the first ``Np - 1`` image tokens: UniVLA's own choice,
which its evaluation repeats), and the latent-action states are those at the input positions of the labelled
latent-action tokens (``labels > <PAD>``: history tokens in the prompt are labelled ``IGNORE_INDEX`` and not read).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from glad_train.errors import DataMismatchError
from glad_train.model.action_decoder import ActionDecoder
from glad_train.model.losses import AlignmentHead, ObjectiveTerms, distill_loss, term
from glad_train.model.preprocess import pixel_values

__all__ = ["ActionLosses", "PosttrainModel", "PosttrainOutput", "action_losses"]

LATENT_TOKENS = 4  # UniVLA's four <ACT_k> per step


@dataclass
class ActionLosses:
    ce: torch.Tensor
    l1: torch.Tensor
    l1_first_step: torch.Tensor
    pred_action: torch.Tensor  # [B, window, action_dim]
    output: Any  # the student's forward output (logits, hidden states)

    @property
    def total(self) -> torch.Tensor:
        return self.ce + self.l1


def action_losses(student: Any, decoder: ActionDecoder, *, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                  pixel_values: torch.Tensor, labels: torch.Tensor, actions: torch.Tensor,
                  pad_token_id: int | None = None) -> ActionLosses:  # fmt: skip
    """UniVLA's post-training losses for one batch (``Wrapped_Model.forward`` and ``action_decoder_forward``):
    ``student`` is UniVLA (LoRA-wrapped or not), ``pixel_values`` as :func:`glad_train.model.pixel_values` makes
    them, ``actions`` ``[B, window, action_dim]`` normalised. The decoder runs in float32 on the states.
    ``pad_token_id``: ``<PAD>``, the latent-action tokens' ids are above it (default: the student config's)."""
    if pad_token_id is None:
        pad_token_id = int(student.config["pad_token_id"])
    out = student(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values, labels=labels,
                  output_hidden_states=True)  # fmt: skip
    states = out.hidden_states[-1]
    patches = states.shape[1] - input_ids.shape[1]  # the sequence is BOS, Np image tokens, the other T - 1 tokens
    chosen = labels > pad_token_id
    counts = chosen.sum(dim=1)
    if not bool((counts == LATENT_TOKENS).all()):
        raise DataMismatchError(f"every sample needs {LATENT_TOKENS} labelled latent-action tokens, got "
                                f"{counts.tolist()}")  # fmt: skip
    latent = states[:, patches:][chosen].reshape(len(states), LATENT_TOKENS, states.shape[-1])
    with torch.autocast(states.device.type, enabled=False):  # UniVLA runs its decoder outside autocast, in fp32
        pred = decoder(latent.float(), states[:, :patches].float())
        l1 = F.l1_loss(pred, actions.float(), reduction="none")
    return ActionLosses(ce=out.loss, l1=l1.mean(), l1_first_step=l1[:, 0].mean(), pred_action=pred, output=out)


@dataclass
class PosttrainOutput(ObjectiveTerms):
    """The post-training objective's terms, named once (as ``GladOutput`` for pretraining)."""

    loss: torch.Tensor = term(loss=True)  # action_ce + action_l1 + λ·distill
    action_ce: torch.Tensor = term(loss=True)
    action_l1: torch.Tensor = term(loss=True)
    action_l1_first_step: torch.Tensor = term(loss=False)
    action_accuracy: torch.Tensor = term(loss=False)  # of the four target latent-action tokens, greedy
    distill: torch.Tensor | None = term(loss=True, default=None)  # None: no alignment (--no-align), no term


class PosttrainModel(nn.Module):
    """The (LoRA-wrapped) student, UniVLA's action decoder and the alignment head as one module: what DDP wraps or
    FSDP shards. ``teacher_dim`` ``None``: no alignment head and no targets, UniVLA's recipe alone (the ablation
    baseline)."""

    def __init__(self, student: Any, decoder: ActionDecoder, teacher_dim: int | None, pad_token_id: int,
                 distill_weight: float = 1.0, distill_kind: str = "mse") -> None:  # fmt: skip
        super().__init__()
        self.student, self.decoder = student, decoder
        width = decoder.visual_pool.projection.in_features
        self.align = None if teacher_dim is None else AlignmentHead(width, width, teacher_dim)
        self.pad_token_id, self.distill_weight, self.distill_kind = pad_token_id, distill_weight, distill_kind

    def forward(self, pixels: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                labels: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor | None = None) -> PosttrainOutput:
        losses = action_losses(self.student, self.decoder, input_ids=input_ids, attention_mask=attention_mask,
                               pixel_values=pixel_values(pixels), labels=labels, actions=actions,
                               pad_token_id=self.pad_token_id)  # fmt: skip
        out = losses.output
        patches = out.hidden_states[-1].shape[1] - input_ids.shape[1]
        image_states = out.hidden_states[-1][:, 1 : 1 + patches]  # the image tokens, as pretraining aligns them
        distill = None
        if self.align is not None:
            distill = distill_loss(self.align(image_states), targets, self.distill_kind)
        predicted = out.logits[:, patches:-1].argmax(-1)  # input token p >= 1 is predicted at Np + p - 1
        shifted = labels[:, 1:]
        chosen = shifted > self.pad_token_id
        accuracy = (predicted == shifted)[chosen].float().mean()
        return PosttrainOutput(
            loss=losses.total if distill is None else losses.total + self.distill_weight * distill,
            action_ce=losses.ce,
            action_l1=losses.l1,
            distill=distill,
            action_l1_first_step=losses.l1_first_step.detach(),
            action_accuracy=accuracy.detach(),
        )
