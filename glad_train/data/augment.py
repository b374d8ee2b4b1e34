"""UniVLA's training augmentation (``image_aug=True``), with the cached teacher targets cropped to match.

UniVLA trains through OpenVLA's RLDS pipeline, which runs dlimp's ``augment_image`` on each (already resized) frame:
a square crop of 90 % of the area (side sqrt(0.9) of each axis) at a random offset, resized back to the frame's size
with TF's ``crop_and_resize``, then brightness (delta in [-0.2, 0.2]), contrast (factor in [0.8, 1.2]), saturation
(factor in [0.8, 1.2]) and hue (delta in [-0.05, 0.05] turns), clipping to [0, 1] after every step. Its evaluation
takes the centre 90 % instead. The cache holds features of the whole frame, so a student shown such a view must be
pulled toward the teacher grid resampled to the region the view shows: ``crop_targets``, not a re-extraction.

One convention serves both sides. A box is ``(top, left, height, width)`` in fractions of the frame; cell (or pixel)
``i`` of an axis of ``n`` covers ``[i/n, (i+1)/n)``; an output cell averages bilinear samples spread evenly over its
bin, as torchvision's ``roi_align(aligned=True)`` does. TF's ``crop_and_resize`` maps a normalized coordinate ``y`` to
pixel centre ``y*(H-1)`` instead; resizing back to the input size, its box ``[y1, y1+h]`` is exactly the box
``top = (y1*(H-1) + (1-h)/2) / H``, height ``h``, in this convention. ``UniVLAAugment`` draws dlimp's ``y1`` and returns
that box, so the image reproduces dlimp's crop and the box it returns is the region the image shows.

Deliberate differences from dlimp: the draws come from numpy's ``default_rng([seed, epoch, index])`` (reproducible
per item, whatever the worker), and every parameter is drawn independently. dlimp passes one seed to every op (before
kvablack/dlimp#5, to every augmentation; since then still to both crop offsets), and a stateless draw of one shape
and seed is one number, so its crop offsets are equal (the crop slides along the diagonal) and, in the old versions,
all five parameters move together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["Box", "Jitter", "UniVLAAugment", "crop_targets", "eval_crop_box", "photometric", "resized_crop"]

Box = tuple[float, float, float, float]
"""``(top, left, height, width)`` as fractions of the frame."""

# Float32 rounding of a box (a few 1e-7) must neither reject a box that ends at the frame's edge nor, in the
# adaptive sample count, turn a bin of exactly one cell into two samples; 1e-5 is far below a pixel of any frame here.
_TOLERANCE = 1e-5


def _boxes(box: Sequence[float] | Sequence[Sequence[float]] | Tensor, batch: int | None) -> Tensor:
    """``box`` as a validated ``[B, 4]`` float64 CPU tensor (``batch=None``: exactly one box is allowed)."""
    boxes = box.detach().to("cpu", torch.float64) if isinstance(box, Tensor) else torch.tensor(box, dtype=torch.float64)
    if boxes.shape == (4,):
        boxes = boxes.expand(1 if batch is None else batch, 4)
    elif batch is None or boxes.shape != (batch, 4):
        wanted = "one box" if batch is None else f"one box or a [{batch}, 4] tensor of boxes"
        raise ValueError(f"expected {wanted} (top, left, height, width), got shape {tuple(boxes.shape)}")
    top, left, height, width = boxes.unbind(1)
    good = (
        boxes.isfinite().all(1)
        & (top >= -_TOLERANCE) & (left >= -_TOLERANCE) & (height > 0) & (width > 0)
        & (top + height <= 1 + _TOLERANCE) & (left + width <= 1 + _TOLERANCE)
    )
    if not good.all():
        i = int((~good).nonzero()[0])
        t, left_, h, w = boxes[i].tolist()
        which = "crop box" if batch is None else f"crop box {i} of the batch"
        raise ValueError(
            f"{which} (top={t}, left={left_}, height={h}, width={w}) must lie inside the frame [0, 1] x [0, 1] "
            "with a positive height and width"
        )
    return boxes


def _taps(start: Tensor, length: Tensor, n_in: int, n_out: int, sampling_ratio: int | None) -> tuple[Tensor, Tensor]:
    """Where one axis of each box reads: ``[B, n_out, taps]`` input indices and weights (each output sums to 1).

    Output ``o`` averages ``S`` bilinear samples at ``start*n_in - 0.5 + (o + (k + 0.5)/S) * bin``, ``bin`` being the
    box's length in cells over ``n_out`` (roi_align, ``aligned=True``). ``S`` is ``sampling_ratio``, or by default
    torchvision's adaptive ``ceil(bin)``: one sample per output where the box is stretched (as every UniVLA crop is, and
    as TF's ``crop_and_resize`` samples the image), so the full box is the identity; ``ceil(bin)`` samples where it is
    shrunk, so a box on cell boundaries pools its cells exactly. Positions are clamped into ``[0, n_in - 1]`` as
    roi_align does at the border. Computed in float64 on the CPU: boxes are few, and cell boundaries stay exact.
    """
    bins = length * n_in / n_out
    if sampling_ratio is None:
        counts = torch.ceil(bins - _TOLERANCE).clamp(min=1)
    else:
        counts = torch.full_like(bins, sampling_ratio)
    k = torch.arange(int(counts.max()), dtype=torch.float64)
    o = torch.arange(n_out, dtype=torch.float64)
    offsets = (k + 0.5) / counts[:, None]
    position = start[:, None, None] * n_in - 0.5 + (o[:, None] + offsets[:, None, :]) * bins[:, None, None]
    position = position.clamp(0, n_in - 1)
    low = position.floor()
    up = position - low
    share = ((k < counts[:, None]) / counts[:, None])[:, None, :]
    index = torch.cat([low, (low + 1).clamp(max=n_in - 1)], dim=2).long()
    return index, torch.cat([(1 - up) * share, up * share], dim=2)


def _resample_axis(values: Tensor, taps: tuple[Tensor, Tensor]) -> Tensor:
    """``[B, P, n, Q]`` → ``[B, P, m, Q]``: output ``o`` of box ``b`` is the weighted sum of its taps' input rows.

    Rows are picked with ``index_select`` over the flattened tensor (contiguous copies) and summed tap by tap, in
    place; not an interpolation matmul, which may run in TF32 on CUDA and would then round even the identity.
    """
    index, weight = taps
    batch, outer, n, inner = values.shape
    base = torch.arange(batch * outer, device=values.device).reshape(batch, outer, 1) * n
    flat = values.reshape(-1, inner)
    index, weight = index.to(values.device), weight.to(values.device, values.dtype)

    def pick(tap: int) -> Tensor:
        return flat.index_select(0, (base + index[:, None, :, tap]).reshape(-1)).reshape(batch, outer, -1, inner)

    out = pick(0).mul_(weight[:, None, :, 0, None])
    for tap in range(1, index.shape[2]):
        out.addcmul_(pick(tap), weight[:, None, :, tap, None])
    return out


def _resample(grid: Tensor, rows: tuple[Tensor, Tensor], cols: tuple[Tensor, Tensor]) -> Tensor:
    """``[B, R, C, D]`` float → ``[B, R', C', D]``: the rows, then the columns."""
    batch, _, width, depth = grid.shape
    tall = _resample_axis(grid.reshape(batch, 1, -1, width * depth), rows)
    return _resample_axis(tall.reshape(batch, -1, width, depth), cols)


def crop_targets(targets: Tensor, grid: tuple[int, int], box: Box | Sequence[Box] | Tensor,
                 out_grid: tuple[int, int] | None = None, sampling_ratio: int | None = None) -> Tensor:
    """The target grid resampled to ``box``: what the teacher would say of the cropped view, cell by cell.

    ``targets`` is ``[Np, D]`` with one box, or ``[B, Np, D]`` with a ``[B, 4]`` tensor (or sequence) of boxes, or
    one box for all; rows are row-major over ``grid = (rows, cols)``. The output has ``out_grid`` cells (default
    ``grid``), on the input's device and in its dtype; the arithmetic is float32. Bilinear ROI-align
    (``roi_align(aligned=True)``'s convention; samples per bin: see ``_taps``). The full box returns (finite)
    ``targets`` exactly: each output reads one input cell with weight 1 and its neighbour with weight 0.
    """
    rows, cols = grid
    out_rows, out_cols = grid if out_grid is None else out_grid
    if targets.dim() not in (2, 3) or targets.shape[-2] != rows * cols:
        raise ValueError(
            f"targets of shape {tuple(targets.shape)} are not [Np, D] or [B, Np, D] with Np = {rows}x{cols}"
        )
    if sampling_ratio is not None and sampling_ratio < 1:
        raise ValueError(f"sampling_ratio must be a positive number of samples per bin, or None; got {sampling_ratio}")
    single = targets.dim() == 2
    batch = targets.unsqueeze(0) if single else targets
    boxes = _boxes(box, None if single else batch.shape[0])
    top, left, height, width = boxes.unbind(1)
    out = _resample(
        batch.float().reshape(batch.shape[0], rows, cols, -1),
        _taps(top, height, rows, out_rows, sampling_ratio),
        _taps(left, width, cols, out_cols, sampling_ratio),
    )
    out = out.reshape(batch.shape[0], out_rows * out_cols, -1).to(targets.dtype)
    return out[0] if single else out


def resized_crop(image: Tensor, box: Box, size: tuple[int, int] | None = None) -> Tensor:
    """``image`` ``[C, H, W]`` (float) cut to ``box`` and resized to ``size`` (default ``(H, W)``): float32.

    The same sampling as ``crop_targets``, so image and targets are cut alike. Enlarging (every UniVLA crop) it is
    plain bilinear point sampling, which is TF's ``crop_and_resize`` and what antialiasing reduces to when enlarging;
    shrinking, it averages ``ceil(bin)`` samples per axis where ``crop_and_resize`` would alias.
    """
    height, width = image.shape[-2:] if size is None else size
    top, left, box_height, box_width = _boxes(box, None).unbind(1)
    out = _resample(
        image.float().permute(1, 2, 0).unsqueeze(0),
        _taps(top, box_height, image.shape[-2], height, None),
        _taps(left, box_width, image.shape[-1], width, None),
    )
    return out[0].permute(2, 0, 1)


def eval_crop_box(area: float = 0.9) -> Box:
    """The centre square box of ``area`` of the frame: UniVLA's evaluation view (and dlimp's centred crop exactly)."""
    side = math.sqrt(area)
    offset = (1 - side) / 2
    return offset, offset, side, side


@dataclass(frozen=True)
class Jitter:
    """One draw of dlimp's photometric augmentation, in TF's terms for images in [0, 1]."""

    brightness: float  # added to every channel
    contrast: float  # factor on each channel's distance from its mean over the image
    saturation: float  # factor on HSV saturation
    hue: float  # added to HSV hue, in turns


def _rgb_to_hsv(image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Hue (in turns), saturation and value, as TF's saturation and hue kernels compute them; greys get hue 0 (their
    channel differences are 0, so the clamped divisor never matters)."""
    red, green, blue = image.unbind(-3)
    value = image.amax(-3)
    chroma = value - image.amin(-3)
    tiny = torch.finfo(image.dtype).tiny
    saturation = chroma / value.clamp(min=tiny)
    chroma = chroma.clamp(min=tiny)
    hue = torch.where(
        value == red,
        (green - blue) / chroma,
        torch.where(value == green, (blue - red) / chroma + 2, (red - green) / chroma + 4),
    )
    return hue / 6 % 1.0, saturation, value


def _hsv_to_rgb(hue: Tensor, saturation: Tensor, value: Tensor) -> Tensor:
    """The inverse of ``_rgb_to_hsv``; a hue of exactly 1.0 (rounding of ``% 1.0``) wraps to red like 0."""
    channels = []
    for n in (5, 3, 1):  # red, green, blue: each channel's place on the hue hexagon
        k = (n + hue * 6) % 6
        channels.append(value - value * saturation * torch.minimum(k, 4 - k).clamp(0, 1))
    return torch.stack(channels, dim=-3)


def photometric(image: Tensor, jitter: Jitter) -> Tensor:
    """dlimp's photometric steps on a float ``[3, H, W]`` image in [0, 1]: brightness, contrast, saturation, hue,
    clipped to [0, 1] after each (as dlimp clips), with TF's definitions (saturation and hue through HSV)."""
    image = (image + jitter.brightness).clamp(0, 1)
    mean = image.mean(dim=(-2, -1), keepdim=True)
    image = ((image - mean) * jitter.contrast + mean).clamp(0, 1)
    hue, saturation, value = _rgb_to_hsv(image)
    image = _hsv_to_rgb(hue, (saturation * jitter.saturation).clamp(0, 1), value).clamp(0, 1)
    hue, saturation, value = _rgb_to_hsv(image)
    return _hsv_to_rgb((hue + jitter.hue) % 1.0, saturation, value).clamp(0, 1)


def _to_unit(image: Tensor) -> Tensor:
    if image.dtype != torch.uint8:
        raise ValueError(f"expected a uint8 [3, H, W] image, got {image.dtype}")
    return image.float() / 255


def _to_uint8(image: Tensor) -> Tensor:
    """TF's ``convert_image_dtype(..., uint8, saturate=True)``, as dlimp ends: scale by 255.5, then truncate."""
    return (image * 255.5).clamp(0, 255).to(torch.uint8)


def _tf_top(offset: float, side: float, pixels: int) -> float:
    """The top (or left) of TF ``crop_and_resize``'s box ``[offset, offset + side]``, resized to ``pixels``, in this
    module's convention (see the module docstring)."""
    return (offset * (pixels - 1) + (1 - side) / 2) / pixels


@dataclass(frozen=True)
class UniVLAAugment:
    """UniVLA's ``image_aug``: ``aug(image, epoch, index)`` → ``(view, box)``; crop the target with ``crop_targets``.

    The draw depends on ``(seed, epoch, index)`` alone, so a resumed run, any worker count and any rank see the same
    views, and each epoch sees new ones. ``eval_view`` is the evaluation view (centre crop, no jitter).
    """

    seed: int
    area: float = 0.9
    brightness: float = 0.2
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05

    def __post_init__(self) -> None:
        if not 0 < self.area <= 1:
            raise ValueError(f"crop area must be in (0, 1], got {self.area}")
        if self.brightness < 0 or not 0 <= self.hue <= 0.5:
            raise ValueError(f"brightness must be >= 0 and hue in [0, 0.5]; got {self.brightness}, {self.hue}")
        for name, (lower, upper) in (("contrast", self.contrast), ("saturation", self.saturation)):
            if not 0 <= lower <= upper:
                raise ValueError(f"{name} range must satisfy 0 <= lower <= upper, got {(lower, upper)}")

    def draw(self, epoch: int, index: int, size: tuple[int, int]) -> tuple[Box, Jitter]:
        """The crop box of an image of ``size = (H, W)`` and the jitter, for item ``index`` of ``epoch``."""
        u = np.random.default_rng([self.seed, epoch, index]).random(6)
        side = math.sqrt(self.area)
        top = _tf_top(float(u[0]) * (1 - side), side, size[0])
        left = _tf_top(float(u[1]) * (1 - side), side, size[1])
        jitter = Jitter(
            brightness=self.brightness * (2 * float(u[2]) - 1),
            contrast=self.contrast[0] + (self.contrast[1] - self.contrast[0]) * float(u[3]),
            saturation=self.saturation[0] + (self.saturation[1] - self.saturation[0]) * float(u[4]),
            hue=self.hue * (2 * float(u[5]) - 1),
        )
        return (top, left, side, side), jitter

    def __call__(self, image: Tensor, epoch: int, index: int) -> tuple[Tensor, Box]:
        """uint8 ``[3, H, W]`` → the augmented uint8 ``[3, H, W]`` and the box it shows."""
        box, jitter = self.draw(epoch, index, (image.shape[-2], image.shape[-1]))
        view = photometric(resized_crop(_to_unit(image), box).clamp(0, 1), jitter)
        return _to_uint8(view), box

    def eval_view(self, image: Tensor) -> tuple[Tensor, Box]:
        """uint8 ``[3, H, W]`` → its centre crop of ``area``, resized back, and that box."""
        box = eval_crop_box(self.area)
        return _to_uint8(resized_crop(_to_unit(image), box).clamp(0, 1)), box
