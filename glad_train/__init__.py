"""glad_train: GLaD distillation of a student VLA from cached teacher features; the teacher never runs here.

    from glad_train import PretrainConfig, pretrain
    result = pretrain(PretrainConfig(cache="store.zarr", out="runs/tiny", steps=50))

Each name is loaded from its submodule on first use: the command line parses and checks its options before torch
is imported.
"""

from featcache import lazy_exports

_EXPORTS = {
    "OPTIM_PRESETS": "config",
    "OptimPreset": "config",
    "PosttrainConfig": "config",
    "PretrainConfig": "config",
    "RunConfig": "config",
    "CheckpointError": "errors",
    "ConfigError": "errors",
    "DataMismatchError": "errors",
    "GladTrainError": "errors",
    "TrainingDivergedError": "errors",
    "RunResult": "train",
    "posttrain": "train",
    "pretrain": "train",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
