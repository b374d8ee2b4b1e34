"""Frames as UniVLA's towers read them: resized to 224x224 and normalised for DINOv2 and SigLIP. Neither timm nor
transformers is imported here, so the data layer's DataLoader workers can resize frames without them."""

from __future__ import annotations

import numpy as np
import torch

from featcache import resize_lanczos
from glad_train.constants import IMAGE_SIZE

__all__ = ["pixel_values", "resize_frame"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # DINOv2's normalisation
IMAGENET_STD = (0.229, 0.224, 0.225)
SIGLIP_MEAN = SIGLIP_STD = (0.5, 0.5, 0.5)


def resize_frame(frame: np.ndarray) -> np.ndarray:
    """One ``[H, W, 3]`` uint8 frame to 224x224 with Pillow's LANCZOS (a=3, antialiased), aspect ratio ignored
    (``resize-naive``); how far that is from UniVLA's TensorFlow resize: see :func:`pixel_values`."""
    return resize_lanczos(frame, IMAGE_SIZE)


def _resize(images: torch.Tensor) -> torch.Tensor:
    frames = [resize_frame(frame.permute(1, 2, 0).numpy()) for frame in images.cpu()]
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).to(images.device)


def _normalise(unit: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    """torchvision's ``normalize``: ``(x - mean) / std`` per channel, in float32."""
    view = (1, 3, 1, 1)
    return (unit - torch.tensor(mean, device=unit.device).view(view)) / torch.tensor(std, device=unit.device).view(view)


def pixel_values(images: torch.Tensor) -> torch.Tensor:
    """uint8 ``[B, 3, H, W]`` RGB → ``[B, 6, 224, 224]`` float32, as UniVLA's ``PrismaticImageProcessor`` makes them.

    /255, then ImageNet's mean and std for DINOv2 (channels 0..2) and mean 0.5, std 0.5 for SigLIP (3..5), in
    torchvision's ``to_tensor`` + ``normalize`` order, so 224x224 frames give UniVLA's values bit for bit.

    Frames of another size are first resized to 224x224 with Pillow's LANCZOS (a=3, antialiased). UniVLA's RLDS
    pipeline does that resize with TensorFlow's ``lanczos3`` (antialias, in float, then rounded to uint8); Pillow is
    the nearest filter available without TensorFlow. Against a float64 model of TF's kernel (256x256, 480x640,
    360x640 and 128x160 synthetic frames with hard edges and noise) Pillow differs by 1 level on 15-21 % of the
    values, by more on under 0.05 %, at most 16 levels: Pillow rounds and clips to uint8 between its horizontal and
    vertical pass, which cuts Lanczos' overshoot at hard edges.
    """
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected uint8 [B, 3, H, W] images, got {images.dtype} {tuple(images.shape)}")
    if images.shape[-2:] != (IMAGE_SIZE, IMAGE_SIZE):
        images = _resize(images)
    unit = images.float().div(255)
    return torch.cat([_normalise(unit, IMAGENET_MEAN, IMAGENET_STD), _normalise(unit, SIGLIP_MEAN, SIGLIP_STD)], dim=1)
