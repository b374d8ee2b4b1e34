"""GLaD's second stage: UniVLA's LIBERO post-training from a pretrained student (``glad-train posttrain``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from glad_train.config.base import ActionMode, Fusion, RunConfig
from glad_train.config.fields import not_offered, option
from glad_train.config.presets import OptimName
from glad_train.errors import ConfigError

__all__ = ["Gripper", "PosttrainConfig"]

Gripper = Literal["auto", "raw", "open-is-one"]

# The shared options post-training cannot honour: each with the values it refuses, and why.
_REFUSED: tuple[tuple[str, Callable[[Any], bool], str], ...] = (
    ("actions", lambda value: value == "bins",
     "--actions bins: post-training predicts latent actions and decodes them to a chunk"),
    ("align_layer", lambda value: value is not None,
     "--align-layer: post-training aligns the last layer, the states its decoder reads"),
    ("fusion", lambda value: value != "late",
     "--fusion early changes the student's forward (the fusion before the projector), which UniVLA's evaluation "
     "does not run: post-training fuses late"),
    ("freeze_vision", lambda value: value,
     "--freeze-vision: post-training trains LoRA on the towers as UniVLA does; the base weights are frozen already"),
)  # fmt: skip


@dataclass(frozen=True)
class PosttrainConfig(RunConfig):
    """GLaD's second stage (``glad-train posttrain``): UniVLA's LIBERO post-training (LoRA on the student, its action
    decoder and the alignment head trained in full) from a store holding the dataset's features and its latent
    actions of window ``window``."""

    # The shared options post-training cannot honour: hidden from its --help (_REFUSED says why, given one).
    actions: ActionMode | None = not_offered(RunConfig, "actions")
    align_layer: int | None = not_offered(RunConfig, "align_layer")
    fusion: Fusion = not_offered(RunConfig, "fusion")
    freeze_vision: bool = not_offered(RunConfig, "freeze_vision")
    action_column: str | None = option(None, "Dataset column of the continuous actions the decoder learns (default "
                                       "'action'); the codes come from the store's latent actions.",
                                       "--action-column", metavar="COLUMN")  # fmt: skip
    optim_preset: OptimName = option("univla-libero", "univla-libero: UniVLA's post-training (AdamW 3.5e-4, weight "
                                     "decay 1e-3, x0.1 at 80 % of the steps); glad-libero: the paper's 3.5e-5.",
                                     "--optim-preset")  # fmt: skip
    lora_rank: int = option(32, "LoRA rank on the student (alpha: min(rank, 16), as UniVLA).", "--lora-rank", minimum=1)
    no_align: bool = option(False, "UniVLA's recipe alone, without GLaD's alignment term (the ablation baseline).",
                            "--no-align")  # fmt: skip
    window: int = option(12, "Actions per chunk; the store's latent actions must be of the same window "
                         "(featcache extract --teacher univla-lam --lam-window 12).", "--window",
                         minimum=1)  # fmt: skip
    decoder_width: int = option(512, "The action decoder's width (UniVLA: 512; a multiple of 64).", "--decoder-width")
    init_decoder: str | None = option(None, "Start the action decoder from this action_decoder.pt.",
                                      "--init-decoder", metavar="FILE", resume="safe")  # fmt: skip
    save_every: int = option(0, "Steps between exports (a checkpoint with the adapter, the merged model, the "
                             "decoder, the alignment head and the statistics; 0: only at the end).", "--save-every",
                             minimum=0, resume="safe")
    gripper: Gripper = option("auto", "The action column's gripper (dimension 6): raw, LIBERO's -1 open / +1 close, "
                              "made 1 = open as UniVLA does; open-is-one, already so (the IPEC LIBERO copies); "
                              "auto: raw where the column has negative values, else open-is-one.",
                              "--gripper")  # fmt: skip
    dataset_name: str | None = option(None, "The key of dataset_statistics.json, which UniVLA's evaluation "
                                      "un-normalises with (libero_spatial, …). Default: the dataset folder's name.",
                                      "--dataset-name")  # fmt: skip

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.decoder_width < 64 or self.decoder_width % 64:
            raise ConfigError(f"--decoder-width must be a multiple of 64, got {self.decoder_width}")
        for name, refused, reason in _REFUSED:
            if refused(getattr(self, name)):
                raise ConfigError(reason)

    def check_paths(self) -> None:
        super().check_paths()
        if self.init_decoder is not None and not Path(self.init_decoder).is_file():
            raise ConfigError(f"--init-decoder {self.init_decoder}: no such file")
