"""Frames paired with their cached targets, tokenised for the student."""

from glad_train.data.actions import (
    CODES_PER_FRAME,
    ActionTokens,
    BinnedActions,
    CodeSource,
    ColumnCodes,
    LatentActions,
    StoreCodes,
)
from glad_train.data.augment import Box, Jitter, UniVLAAugment, crop_targets, eval_crop_box, photometric, resized_crop
from glad_train.data.chunks import (
    ACTION_DIM,
    GRIPPER,
    ActionStatistics,
    PosttrainSamples,
    chunk_frames,
    read_actions,
    univla_gripper,
)
from glad_train.data.dataset import GladDataset, PairedSpec, action_bounds
from glad_train.data.loader import Collate, EpochBatchSampler, make_loader
from glad_train.data.pairing import (
    PairedData,
    check_rows_written,
    frames_of,
    open_latent_actions,
    open_paired,
    split_episodes,
)
from glad_train.data.targets import TargetReader
from glad_train.data.tokens import (
    ACT_TOKENS,
    PAD_TOKEN,
    PROMPT,
    UniVLATokenizer,
    byte_tokenizer,
    load_tokenizer,
    prompt_for,
    sample_ids,
)
from glad_train.data.transforms import Crop, StudentView, teacher_crop

__all__ = [
    "ACTION_DIM",
    "ACT_TOKENS",
    "CODES_PER_FRAME",
    "GRIPPER",
    "PAD_TOKEN",
    "PROMPT",
    "ActionStatistics",
    "ActionTokens",
    "BinnedActions",
    "Box",
    "CodeSource",
    "Collate",
    "ColumnCodes",
    "StoreCodes",
    "Crop",
    "EpochBatchSampler",
    "GladDataset",
    "Jitter",
    "LatentActions",
    "PairedData",
    "PairedSpec",
    "PosttrainSamples",
    "StudentView",
    "TargetReader",
    "UniVLAAugment",
    "UniVLATokenizer",
    "action_bounds",
    "byte_tokenizer",
    "check_rows_written",
    "chunk_frames",
    "crop_targets",
    "eval_crop_box",
    "frames_of",
    "load_tokenizer",
    "make_loader",
    "open_latent_actions",
    "open_paired",
    "photometric",
    "prompt_for",
    "read_actions",
    "resized_crop",
    "sample_ids",
    "split_episodes",
    "teacher_crop",
    "univla_gripper",
]
