"""featcache.resample: Pillow's BICUBIC and LANCZOS resizes in torch, equal to Pillow value for value."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.numpy import load_file

from featcache.resample import pillow_resize
from tests.conftest import REFERENCE_DIR

PILLOW = {"bicubic": Image.Resampling.BICUBIC, "lanczos": Image.Resampling.LANCZOS}


def _pillow(frame: np.ndarray, size: tuple[int, int], name: str) -> np.ndarray:
    return np.asarray(Image.fromarray(frame).resize(size, PILLOW[name])).transpose(2, 0, 1)


def _photographs() -> list[np.ndarray]:
    """Real images: the VGGT reference's photographs and LIBERO's rendered frames."""
    photos = [load_file(REFERENCE_DIR / f"vggt_preprocess_ref_{s}.safetensors")["uint8_rgb"]
              for s in ("256x256", "480x640", "224x320")]  # fmt: skip
    return photos + list(load_file(REFERENCE_DIR / "libero_eval_images_ref_a.safetensors")["agentview_uint8"])


@pytest.mark.parametrize("name", ["bicubic", "lanczos"])
@pytest.mark.parametrize(("shape", "size"), [((256, 256), (518, 518)), ((480, 640), (518, 392)),
                                             ((120, 301), (518, 210)), ((64, 80), (518, 420)),
                                             ((256, 256), (224, 224)), ((600, 900), (100, 77)),
                                             ((50, 60), (60, 30))])  # fmt: skip
def test_random_images_resize_as_pillow_resizes_them(name, shape, size):
    frames = np.random.default_rng(sum(shape)).integers(0, 256, (2, *shape, 3), dtype=np.uint8)
    resized = pillow_resize(torch.from_numpy(frames), size, name).numpy()
    assert resized.shape == (2, 3, size[1], size[0])
    for frame, ours in zip(frames, resized, strict=True):
        np.testing.assert_array_equal(ours, _pillow(frame, size, name))


def test_photographs_and_vggt_s_own_preprocessing_are_matched_exactly():
    """Real frames at VGGT's sizes and the LIBERO student's 224: no value differs from Pillow's, and the resized
    photographs cropped as VGGT crops them are the official preprocessing's output."""
    for photo in _photographs():
        height, width = photo.shape[:2]
        vggt_height = round(height * 518 / width / 14) * 14
        for size, name in (((518, vggt_height), "bicubic"), ((224, 224), "lanczos")):
            ours = pillow_resize(torch.from_numpy(photo)[None], size, name)[0].numpy()
            np.testing.assert_array_equal(ours, _pillow(photo, size, name))
    reference = load_file(REFERENCE_DIR / "vggt_preprocess_ref_480x640.safetensors")
    ours = pillow_resize(torch.from_numpy(reference["uint8_rgb"])[None], (518, 392))[0]
    np.testing.assert_array_equal(ours.float().div(255).numpy(), reference["vggt_crop_518"])


def test_the_sample_data_resizes_as_pillow_resizes_it(sample_dataset):
    from tests.helpers import lerobot_frames

    frames = lerobot_frames(sample_dataset, "observation.images.top", [0, 3, 9])
    ours = pillow_resize(torch.from_numpy(frames), (518, 420)).numpy()
    for frame, resized in zip(frames, ours, strict=True):
        np.testing.assert_array_equal(resized, _pillow(frame, (518, 420), "bicubic"))


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="uint8 frames"):
        pillow_resize(torch.zeros(1, 8, 8, 3), (4, 4))
    with pytest.raises(ValueError, match="filter must be one of bicubic, lanczos"):
        pillow_resize(torch.zeros(1, 8, 8, 3, dtype=torch.uint8), (4, 4), "nearest")
