"""Gray and RGBA frames become RGB by one rule on both sides: what featcache extracts from is what glad-train trains
on."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from featcache.images import to_rgb
from featcache.sources.decode import decode_png
from glad_train.data.dataset import _uint8_hwc

RNG = np.random.default_rng(0)
GRAY = RNG.integers(0, 256, (6, 5), dtype=np.uint8)
RGBA = RNG.integers(0, 256, (6, 5, 4), dtype=np.uint8)


def test_gray_is_repeated_and_alpha_dropped():
    assert to_rgb(GRAY).shape == (6, 5, 3) and (to_rgb(GRAY) == GRAY[:, :, None]).all()
    assert np.array_equal(to_rgb(GRAY[:, :, None]), to_rgb(GRAY))
    assert np.array_equal(to_rgb(RGBA), RGBA[:, :, :3]) and to_rgb(RGBA).flags.c_contiguous
    assert np.array_equal(to_rgb(RGBA[:, :, :3]), RGBA[:, :, :3])


def test_extraction_and_training_see_the_same_rgb_of_a_gray_or_rgba_camera():
    for frame in (GRAY[:, :, None], RGBA):
        png = cv2.imencode(".png", frame if frame.shape[2] == 1 else cv2.cvtColor(frame, cv2.COLOR_RGBA2BGRA))[1]
        extracted = decode_png(png.tobytes(), "test")  # featcache's decoding
        trained = _uint8_hwc(torch.from_numpy(frame).permute(2, 0, 1).float() / 255)  # lerobot's [C, H, W] floats
        assert np.array_equal(extracted, to_rgb(frame)) and np.array_equal(trained, to_rgb(frame))
