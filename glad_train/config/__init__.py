"""Each recipe's configuration: a frozen dataclass whose fields are its options (``base``: the groups every recipe
shares; ``pretrain``, ``posttrain``: each recipe's own), the optimiser presets (``presets``), and the field
declarations the command line, the checks and resume read (``fields``). Torch-free: the command line parses and
checks its options before torch is imported."""

from glad_train.config.base import TARGET_ARRAYS, RunConfig
from glad_train.config.fields import resume_fields
from glad_train.config.posttrain import PosttrainConfig
from glad_train.config.presets import IMAGE_AUG_DEFAULT, OPTIM_PRESETS, OptimPreset, optim_preset
from glad_train.config.pretrain import PretrainConfig

__all__ = ["IMAGE_AUG_DEFAULT", "OPTIM_PRESETS", "RESUME_CHECKED_FIELDS", "RESUME_SAFE_FIELDS", "TARGET_ARRAYS",
           "OptimPreset", "PosttrainConfig", "PretrainConfig", "RunConfig", "optim_preset"]

# Every recipe's fields a resumed run may change (``resume="safe"``), or change while what they stand for stays
# (``resume="checked"``): declared with each field.
RESUME_SAFE_FIELDS = resume_fields(PretrainConfig, "safe") | resume_fields(PosttrainConfig, "safe")
RESUME_CHECKED_FIELDS = resume_fields(PretrainConfig, "checked") | resume_fields(PosttrainConfig, "checked")
