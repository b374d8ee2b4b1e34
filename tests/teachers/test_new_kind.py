"""A new kind of geometry teacher is its own few lines and one registration: here a toy trunk (one linear map of each
14-pixel patch), its config and spec, registered with a new array and a new preprocessing, is resolved by name,
extracted into a store, verified by recomputation and its region shown to the student, with no other code touched."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from featcache.arrays import ARRAY_KINDS, FEATURES, register_array_kind
from featcache.crop import PREPROCESSINGS, Preprocessing, register_preprocessing, whole_frame
from featcache.teachers.base import read_config_json
from featcache.teachers.common.frozen import frozen_random
from featcache.teachers.common.settings import check_layer
from featcache.teachers.common.spec import PooledPatchSpec, pooled_kind
from featcache.teachers.kinds import TEACHER_KINDS, register_teacher

SIDE = 56  # every frame resized to 56x56: 4x4 patches


@dataclass(frozen=True)
class ToyConfig:
    feature_dim: int = 8
    patch_size: int = 14
    depth: int = 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ToyConfig:
        return cls(**data)

    @classmethod
    def from_json(cls, path) -> ToyConfig:
        return cls.from_dict(read_config_json(path))


class ToyTrunk(nn.Module):
    patch_start_idx = 0

    def __init__(self, config: ToyConfig) -> None:
        super().__init__()
        self.config = config
        self.proj = nn.Linear(3 * config.patch_size**2, config.feature_dim)

    def layer_output(self, images: torch.Tensor, layer: int) -> torch.Tensor:
        check_layer(layer, self.config.depth)
        batch, frames = images.shape[:2]
        patches = F.unfold(images.flatten(0, 1), self.config.patch_size, stride=self.config.patch_size)
        return self.proj(patches.transpose(1, 2)).reshape(batch, frames, -1, self.config.feature_dim)


def random_toy(config: ToyConfig, seed: int = 0) -> ToyTrunk:
    return frozen_random(lambda: ToyTrunk(config), seed)


def resize_toy(frames: np.ndarray) -> torch.Tensor:
    pixels = torch.from_numpy(frames).permute(0, 3, 1, 2).float()
    return F.interpolate(pixels, size=(SIDE, SIDE), mode="bilinear").round().clamp(0, 255).to(torch.uint8)


@dataclass(frozen=True)
class ToySpec(PooledPatchSpec):
    array: ClassVar[str] = "toy_features"
    config_kind: ClassVar[type] = ToyConfig
    preprocessing: ClassVar[str] = "toy-bilinear-56"

    def patch_grid(self, frame_hw: tuple[int, int]) -> tuple[int, int]:
        return SIDE // self.config.patch_size, SIDE // self.config.patch_size

    def trunk(self) -> tuple[Any, Any, Any, Any]:
        return random_toy, None, resize_toy, None  # no resize on the device: --preprocess cpu only


TOY = pooled_kind(
    name="Toy",
    help="a toy ({presets}: toy_features)",
    presets={"toy-tiny": ToyConfig()},
    custom="toy-custom",
    spec=ToySpec,
    check_weights=lambda path, config: None,
    weights_hint="PATH",
)


@pytest.fixture
def toy_kind():
    """The three declarations a new kind makes, taken back afterwards."""
    register_array_kind(replace(ARRAY_KINDS[FEATURES], name=ToySpec.array, extract_hint="--teacher toy-tiny"))
    register_preprocessing(Preprocessing(ToySpec.preprocessing, whole_frame))
    register_teacher(TOY)
    yield TOY
    del TEACHER_KINDS[TOY.name], PREPROCESSINGS[ToySpec.preprocessing], ARRAY_KINDS[ToySpec.array]


def test_a_registered_kind_is_resolved_extracted_and_verified_like_the_built_in_ones(toy_kind, sample_dataset,
                                                                                     tmp_path):  # fmt: skip
    from featcache.runner import ExtractOptions, extract
    from featcache.sources import SourceSpec
    from featcache.store import open_store
    from featcache.teachers.registry import resolve_teacher, spec_from_provenance
    from featcache.verify import verify_store
    from glad_train.data.transforms import teacher_crop
    from tests.helpers import lerobot_frames

    spec = resolve_teacher("toy-tiny", random_init=True, seed=3, grid=(2, 2), window=2)
    assert isinstance(spec, ToySpec) and spec.row_shape == (4, 8) and spec_from_provenance(spec.provenance()) == spec
    out = tmp_path / "toy.zarr"
    summary = extract(SourceSpec(root=str(sample_dataset)), spec, ExtractOptions(out=str(out), frames_per_shard=8))
    assert summary.complete
    store = open_store(out, array="toy_features")
    assert store.provenance.teacher.name == "toy-tiny" and store.provenance.teacher.params["preprocessing"] == (
        "toy-bilinear-56")  # fmt: skip
    camera = store.cameras[0]
    frames = lerobot_frames(sample_dataset, camera, [0, 1])
    expected = spec.build().targets(np.stack([frames[[0, 0]], frames], axis=1)).numpy()
    np.testing.assert_allclose(store.targets(camera, [0, 1]).astype(np.float32), expected, rtol=2e-3, atol=2e-3)
    report = verify_store(out, recompute=2, array="toy_features")
    assert not report.problems and report.recomputed == 2
    assert teacher_crop(64, 80, "toy-bilinear-56").height == 64  # the student is shown the region it saw
