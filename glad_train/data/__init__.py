"""Frames paired with their cached targets, tokenised for the student."""

from glad_train.data.augment import Box, Jitter, UniVLAAugment, crop_targets, eval_crop_box, photometric, resized_crop
from glad_train.data.dataset import GladDataset, PairedSpec, action_bounds
from glad_train.data.loader import Collate, EpochBatchSampler, make_loader
from glad_train.data.pairing import PairedData, check_rows_written, frames_of, open_paired, split_episodes
from glad_train.data.targets import TargetReader
from glad_train.data.tokens import PROMPT, ActionTokenizer, ByteTokenizer, HFTokenizer, load_tokenizer, prompt_for
from glad_train.data.transforms import Crop, StudentView, teacher_crop

__all__ = [
    "PROMPT",
    "ActionTokenizer",
    "Box",
    "ByteTokenizer",
    "Collate",
    "Crop",
    "EpochBatchSampler",
    "GladDataset",
    "HFTokenizer",
    "Jitter",
    "PairedData",
    "PairedSpec",
    "StudentView",
    "TargetReader",
    "UniVLAAugment",
    "action_bounds",
    "check_rows_written",
    "crop_targets",
    "eval_crop_box",
    "frames_of",
    "load_tokenizer",
    "make_loader",
    "open_paired",
    "photometric",
    "prompt_for",
    "resized_crop",
    "split_episodes",
    "teacher_crop",
]
