"""UniVLA's augmentation: targets cropped by ROI-align to the same box as the image; views reproducible per item."""

from __future__ import annotations

import colorsys
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from glad_train.data import Jitter, UniVLAAugment, crop_targets, eval_crop_box, photometric, resized_crop

SIDE = math.sqrt(0.9)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _targets(*batch: int, grid=(16, 16), dim=8, dtype=torch.float32) -> torch.Tensor:
    generator = torch.Generator().manual_seed(0)
    return torch.randn(*batch, grid[0] * grid[1], dim, generator=generator).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("grid", [(16, 16), (4, 6)])
@pytest.mark.parametrize("batch", [(), (3,)])
def test_the_full_box_is_the_identity_exactly(dtype, grid, batch):
    targets = _targets(*batch, grid=grid, dtype=dtype)
    assert torch.equal(crop_targets(targets, grid, (0.0, 0.0, 1.0, 1.0)), targets)


@pytest.mark.parametrize(
    ("out_grid", "kernel"), [((4, 4), (2, 2)), ((8, 8), (1, 1)), ((1, 1), (8, 8)), ((2, 4), (4, 2))]
)
def test_boxes_on_cell_boundaries_pool_the_covered_cells_exactly(out_grid, kernel):
    """Cells [4:12, 8:16] of a 16x16 grid: every output cell is the plain mean of the input cells it covers."""
    values = torch.randint(-50, 50, (256, 3), generator=torch.Generator().manual_seed(1)).float() * 4
    covered = values.reshape(16, 16, 3)[4:12, 8:16].permute(2, 0, 1)
    expected = F.avg_pool2d(covered[None], kernel)[0].permute(1, 2, 0).reshape(-1, 3)
    assert torch.equal(crop_targets(values, (16, 16), (0.25, 0.5, 0.5, 0.5), out_grid=out_grid), expected)


def test_a_batch_of_boxes_equals_one_call_per_sample():
    targets = _targets(4)
    augment = UniVLAAugment(seed=5)
    boxes = [augment.draw(0, i, (224, 224))[0] for i in range(3)] + [(0.25, 0.5, 0.5, 0.5)]
    for out_grid in [None, (4, 4)]:
        batched = crop_targets(targets, (16, 16), torch.tensor(boxes), out_grid=out_grid)
        for i, box in enumerate(boxes):
            assert torch.equal(batched[i], crop_targets(targets[i], (16, 16), torch.tensor(box), out_grid=out_grid))
    one_for_all = crop_targets(targets, (16, 16), eval_crop_box())
    assert torch.equal(one_for_all, torch.stack([crop_targets(t, (16, 16), eval_crop_box()) for t in targets]))


def test_a_training_crop_moves_each_target_cell_by_the_crop():
    """A target linear in the cell's centre stays linear: the output cell's value is where its centre lies (a box
    whose samples all fall between cell centres, where roi_align's border clamp does not act)."""
    box = top, left, height, width = (0.03, 0.02, SIDE, SIDE)
    centres = (torch.arange(16, dtype=torch.float64) + 0.5) / 16
    targets = torch.stack(torch.meshgrid(centres, centres, indexing="ij"), dim=-1).reshape(256, 2)
    cropped = crop_targets(targets, (16, 16), box).double().reshape(16, 16, 2)
    torch.testing.assert_close(cropped[:, 0, 0], top + centres * height, rtol=0, atol=1e-6)
    torch.testing.assert_close(cropped[0, :, 1], left + centres * width, rtol=0, atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16, torch.float64])
def test_shape_dtype_and_device_are_kept(device, dtype):
    targets = _targets(2, dtype=dtype).to(device)
    boxes = torch.tensor([eval_crop_box(), (0.1, 0.0, 0.5, 0.9)], device=device)
    out = crop_targets(targets, (16, 16), boxes)
    assert out.shape == targets.shape and out.dtype == dtype and out.device == targets.device
    assert crop_targets(targets[0], (16, 16), eval_crop_box(), out_grid=(4, 2)).shape == (8, 8)


@pytest.mark.parametrize(
    "box",
    [(-0.1, 0.0, 0.5, 0.5), (0.0, 0.0, 0.0, 0.5), (0.0, 0.2, 0.5, -0.1), (0.6, 0.0, 0.5, 0.5), (0.0, 0.5, 1.0, 0.6),
     (float("nan"), 0.0, 0.5, 0.5)],
)
def test_a_box_outside_the_frame_or_without_area_is_refused_by_name(box):
    with pytest.raises(ValueError, match=rf"crop box \(top={box[0]}, left={box[1]}, height={box[2]}, width={box[3]}\)"):
        crop_targets(_targets(), (16, 16), box)
    with pytest.raises(ValueError, match=r"crop box 1 of the batch \(top="):
        crop_targets(_targets(2), (16, 16), [eval_crop_box(), box])


def test_targets_that_do_not_fit_the_grid_or_boxes_the_batch_are_refused():
    with pytest.raises(ValueError, match=r"Np = 16x16"):
        crop_targets(_targets(grid=(4, 4)), (16, 16), eval_crop_box())
    with pytest.raises(ValueError, match=r"\[3, 4\] tensor of boxes"):
        crop_targets(_targets(3), (16, 16), torch.tensor([eval_crop_box()] * 2))
    with pytest.raises(ValueError, match=r"sampling_ratio"):
        crop_targets(_targets(), (16, 16), eval_crop_box(), sampling_ratio=0)


def _image(height=48, width=64, seed=0) -> torch.Tensor:
    return torch.randint(0, 256, (3, height, width), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_the_augmentation_is_a_function_of_seed_epoch_and_index():
    image = _image()
    view, box = UniVLAAugment(seed=3)(image, epoch=2, index=11)
    again, same_box = UniVLAAugment(seed=3)(image, epoch=2, index=11)
    assert torch.equal(view, again) and box == same_box
    assert view.shape == image.shape and view.dtype == torch.uint8
    for other in [UniVLAAugment(seed=3)(image, 2, 12), UniVLAAugment(seed=3)(image, 3, 11),
                  UniVLAAugment(seed=4)(image, 2, 11)]:
        assert other[1] != box and not torch.equal(other[0], view)


def test_the_draws_span_univlas_ranges():
    augment = UniVLAAugment(seed=0)
    draws = [augment.draw(0, i, (224, 224)) for i in range(400)]
    boxes = torch.tensor([box for box, _ in draws], dtype=torch.float64)
    jitters = torch.tensor([[j.brightness, j.contrast, j.saturation, j.hue] for _, j in draws], dtype=torch.float64)
    assert torch.all(boxes[:, 2:] == SIDE)
    assert boxes[:, :2].min() >= 0 and boxes[:, :2].max() <= 1 - SIDE
    assert boxes[:, :2].min() < 0.1 * (1 - SIDE) and boxes[:, :2].max() > 0.9 * (1 - SIDE)
    assert not torch.equal(boxes[:, 0], boxes[:, 1])  # independent offsets, unlike dlimp's diagonal
    for column, (lower, upper) in enumerate([(-0.2, 0.2), (0.8, 1.2), (0.8, 1.2), (-0.05, 0.05)]):
        values = jitters[:, column]
        assert lower <= values.min() < lower + 0.05 * (upper - lower)
        assert upper - 0.05 * (upper - lower) < values.max() <= upper


def _tf_crop_and_resize(image: torch.Tensor, y1: float, x1: float, side: float) -> torch.Tensor:
    """TF's crop_and_resize to the input size: bilinear at ``y1*(H-1) + i*side*(H-1)/(H-1)``, i.e. align_corners."""
    height, width = image.shape[-2:]
    ys = torch.linspace(2 * y1 - 1, 2 * (y1 + side) - 1, height, dtype=torch.float64)
    xs = torch.linspace(2 * x1 - 1, 2 * (x1 + side) - 1, width, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij")[::-1], dim=-1)[None]
    return F.grid_sample(image.double()[None], grid, mode="bilinear", align_corners=True)[0]


@pytest.mark.parametrize("size", [(224, 224), (48, 64)])
def test_the_training_crop_is_dlimps_crop_and_resize_of_the_box_it_returns(size):
    image = _image(*size).float() / 255
    for index in range(3):
        (top, left, side, _), _ = UniVLAAugment(seed=9).draw(0, index, size)
        y1 = (top * size[0] - (1 - side) / 2) / (size[0] - 1)  # back to dlimp's normalized offset
        x1 = (left * size[1] - (1 - side) / 2) / (size[1] - 1)
        assert 0 <= y1 <= 1 - side and 0 <= x1 <= 1 - side
        expected = _tf_crop_and_resize(image, y1, x1, side).float()
        torch.testing.assert_close(resized_crop(image, (top, left, side, side)), expected, rtol=0, atol=2e-6)


def test_the_eval_box_is_the_centred_90_percent():
    top, left, height, width = eval_crop_box()
    assert height * width == pytest.approx(0.9, abs=1e-12) and height == width
    assert top + height / 2 == pytest.approx(0.5, abs=1e-12) and left + width / 2 == pytest.approx(0.5, abs=1e-12)
    image = _image()
    view, box = UniVLAAugment(seed=0).eval_view(image)
    assert box == eval_crop_box()
    offset = (1 - SIDE) / 2  # centred, TF's normalized box and this module's coincide
    expected = (_tf_crop_and_resize(image.float() / 255, offset, offset, SIDE) * 255.5).clamp(0, 255).to(torch.uint8)
    assert (view.int() - expected.int()).abs().max() <= 1


@pytest.mark.parametrize("grey", [0, 128, 255])
def test_a_constant_grey_image_stays_a_valid_flat_grey(grey):
    image = torch.full((3, 32, 40), grey, dtype=torch.uint8)
    augment = UniVLAAugment(seed=1)
    for index in range(5):
        view, _ = augment(image, epoch=0, index=index)
        assert view.shape == image.shape and view.dtype == torch.uint8
        assert torch.equal(view[0], view[1]) and torch.equal(view[1], view[2])  # grey has no hue to turn
        assert view.max() - view.min() <= 1
        jitter = augment.draw(0, index, (32, 40))[1]
        expected = min(max(grey / 255 + jitter.brightness, 0.0), 1.0) * 255
        assert abs(view.float().mean().item() - expected) <= 1


def test_photometric_follows_dlimps_order_and_tfs_definitions():
    image = torch.rand(3, 4, 5, generator=torch.Generator().manual_seed(4))
    jitter = Jitter(brightness=0.1, contrast=1.15, saturation=0.85, hue=-0.04)
    step = (image + jitter.brightness).clamp(0, 1)
    mean = step.mean(dim=(1, 2), keepdim=True)
    step = ((step - mean) * jitter.contrast + mean).clamp(0, 1)
    expected = torch.empty_like(step)
    for y in range(4):
        for x in range(5):
            h, s, v = colorsys.rgb_to_hsv(*step[:, y, x].tolist())
            rgb = [min(max(c, 0.0), 1.0) for c in colorsys.hsv_to_rgb(h, min(max(s * jitter.saturation, 0.0), 1.0), v)]
            h, s, v = colorsys.rgb_to_hsv(*rgb)
            expected[:, y, x] = torch.tensor(colorsys.hsv_to_rgb((h + jitter.hue) % 1.0, s, v))
    torch.testing.assert_close(photometric(image, jitter), expected, rtol=0, atol=1e-5)


# ── the teacher's own patch grid ─────────────────────────────────────────────────────────────────────────────
# VGGT sees a square frame as 37x37 patches (518 / 14). A box on patch boundaries: rows [1, 33), columns [4, 36).
PATCHES = (37, 37)
PATCH_BOX = (1 / 37, 4 / 37, 32 / 37, 32 / 37)


def _smooth_frames(count: int) -> np.ndarray:
    """``[count, 1, 256, 256, 3]`` uint8 windows: smooth random colour fields (bicubic from 6x6), so the teacher's
    tokens vary across the frame on the scale of a few patches."""
    generator = torch.Generator().manual_seed(7)
    low = torch.rand(count, 3, 6, 6, generator=generator)
    images = F.interpolate(low, size=(256, 256), mode="bicubic", align_corners=False).clamp(0, 1)
    return (images * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()[:, None]


@pytest.fixture(scope="module")
def teacher_patches() -> torch.Tensor:
    """The random-weight tiny teacher's native patch tokens ``[2, 37*37, D]`` of two frames (grid 37x37: the
    teacher's adaptive pooling to its own patch grid is the identity)."""
    from featcache.teachers.registry import build_teacher, resolve_teacher

    teacher = build_teacher(resolve_teacher("vggt-tiny", random_init=True, seed=1, grid=PATCHES))
    patches = teacher.targets(_smooth_frames(2))
    assert patches.shape[:2] == (2, PATCHES[0] * PATCHES[1])
    return patches


def _pooled_patches_in_box(patches: torch.Tensor) -> torch.Tensor:
    """The exact mean of each 4x4 block of the patches inside ``PATCH_BOX``: ``[B, 8*8, D]``."""
    depth = patches.shape[-1]
    inside = patches.reshape(-1, *PATCHES, depth)[:, 1:33, 4:36].permute(0, 3, 1, 2)
    return F.avg_pool2d(inside, 4).permute(0, 2, 3, 1).reshape(-1, 64, depth)


def _token_cosines(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.cosine_similarity(a.double(), b.double(), dim=-1)


def test_a_crop_of_the_teachers_own_patch_grid_pooled_is_matched(teacher_patches):
    """Tolerances. Native grid, box on patch boundaries: the exact 4x4 pooling of the covered patches to float32
    rounding (atol 1e-5 on tokens of magnitude ~3). From the cache's pooled grids (the teacher's own adaptive pooling,
    whose cells do not fall on patch boundaries): mean token cosine >= 0.98 from 16x16 and >= 0.99 from 32x32, every
    token >= 0.9 (measured with this teacher and seed: 0.993 / 0.997, worst token 0.96 / 0.98), and an error
    (1 - cosine) under half that of the same box shifted by 1/64 of the frame (a quarter of a 16x16 cell; measured
    0.25 / 0.10 of it), so the tolerance does resolve a misregistered box."""
    from featcache.teachers.common.pooled import pool_patch_tokens

    truth = _pooled_patches_in_box(teacher_patches)
    exact = crop_targets(teacher_patches, PATCHES, PATCH_BOX, out_grid=(8, 8))
    torch.testing.assert_close(exact, truth, rtol=0, atol=1e-5)

    top, left, height, width = PATCH_BOX
    shifted = (top + 1 / 64, left - 1 / 64, height, width)
    for grid, mean_floor in [((16, 16), 0.98), ((32, 32), 0.99)]:
        cached = pool_patch_tokens(teacher_patches, *PATCHES, grid)  # the teacher's pooling to --grid
        aligned = _token_cosines(crop_targets(cached, grid, PATCH_BOX, out_grid=(8, 8)), truth)
        misaligned = _token_cosines(crop_targets(cached, grid, shifted, out_grid=(8, 8)), truth)
        assert aligned.mean() >= mean_floor and aligned.min() >= 0.9, (grid, aligned.mean(), aligned.min())
        assert 1 - aligned.mean() < 0.5 * (1 - misaligned.mean()), (grid, aligned.mean(), misaligned.mean())
