"""The teacher equals the official VGGT aggregator, loads the published checkpoint layout, and pools as specified."""

from __future__ import annotations

import dataclasses
import json
import weakref

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch.utils._python_dispatch import TorchDispatchMode

from featcache.crop import crop_size
from featcache.errors import TeacherError, WeightsMismatchError
from featcache.teachers.common.checkpoints import file_sha256
from featcache.teachers.vggt import (
    PRESETS,
    Aggregator,
    TargetSpec,
    VGGTConfig,
    VGGTTeacher,
    activation_bytes_per_frame,
    load_aggregator,
    patch_grid,
    pool_patch_tokens,
    preprocess_frame,
    random_aggregator,
    window_positions,
)
from featcache.teachers.common.rope import RotaryPositionEmbedding2D, token_positions


@pytest.fixture(scope="module")
def tiny_config(reference_dir) -> VGGTConfig:
    return VGGTConfig.from_json(reference_dir / "vggt_tiny_ref_a.json")


@pytest.fixture(scope="module")
def tiny_weights(reference_dir):
    return reference_dir / "vggt_tiny_ref_a.weights.safetensors"


@pytest.fixture(scope="module")
def tiny_io(reference_dir) -> dict[str, torch.Tensor]:
    return load_file(reference_dir / "vggt_tiny_ref_a.io.safetensors")


@pytest.fixture(scope="module")
def tiny_aggregator(tiny_weights, tiny_config) -> Aggregator:
    return load_aggregator(tiny_weights, tiny_config)


def assert_close_to_reference(ours: torch.Tensor, reference: torch.Tensor) -> None:
    assert ours.shape == reference.shape
    error = (ours - reference).abs().max().item()
    assert error <= 1e-4 * reference.abs().max().item(), error


def test_config_reads_reference_json(tiny_config):
    assert tiny_config.embed_dim == 64 and tiny_config.patch_embed.depth == 2
    assert VGGTConfig.from_dict(tiny_config.to_dict()) == tiny_config
    assert tiny_config.feature_dim == 128 and tiny_config.patch_start_idx == 5


def test_config_rejects_unknown_fields():
    with pytest.raises(TeacherError, match="unknown VGGT config field.*img_sise"):
        VGGTConfig.from_dict({"img_sise": 518})


def test_aggregator_reproduces_reference_outputs(tiny_aggregator, tiny_io):
    images = tiny_io["images_uint8"].float() / 255
    outputs, patch_start = tiny_aggregator(images)
    assert patch_start == 5 and len(outputs) == 2
    assert_close_to_reference(outputs[0], tiny_io["layer0_all_tokens"])
    assert_close_to_reference(outputs[-1], tiny_io["last_layer_all_tokens"])


def test_pooling_reproduces_reference_pooled_tokens(tiny_io):
    patches = tiny_io["last_layer_all_tokens"][:, :, 5:]
    assert_close_to_reference(pool_patch_tokens(patches, 37, 37, (16, 16)), tiny_io["last_layer_patch_tokens_pooled16"])


def test_window_target_reproduces_reference_last_frame(tiny_aggregator, tiny_io):
    # The reference runs both frames as one sequence: with a window of 2, the target is its second frame's.
    images = tiny_io["images_uint8"].float() / 255
    target = VGGTTeacher(tiny_aggregator, TargetSpec(window=2)).encode(images)
    assert_close_to_reference(target, tiny_io["last_layer_patch_tokens_pooled16"][:, 1])


def test_vggt_1b_preset_matches_published_state_dict(reference_dir):
    rows = [line.split("\t") for line in (reference_dir / "vggt_1b_state_dict.tsv").read_text().splitlines()[1:]]
    published = {key: tuple(int(n) for n in shape.split(",") if n) for key, shape in rows if key.startswith("aggregator.")}
    with torch.device("meta"):
        model = Aggregator(PRESETS["vggt-1b"])
    ours = {"aggregator." + k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert len(published) == 1210
    assert ours == published
    assert sum(p.numel() for p in model.parameters()) == 909_112_320


def _published_state_dict(reference_dir) -> dict[str, torch.Tensor]:
    rows = [line.split("\t") for line in (reference_dir / "vggt_1b_state_dict.tsv").read_text().splitlines()[1:]]
    return {key: torch.empty([int(n) for n in shape.split(",") if n], device="meta") for key, shape in rows}


def test_vggt_1b_checkpoint_with_heads_loads(reference_dir):
    state = _published_state_dict(reference_dir)
    assert any(key.startswith("camera_head.") for key in state)
    model = load_aggregator(state, PRESETS["vggt-1b"])
    assert not model.training
    assert sum(p.numel() for p in model.parameters()) == 909_112_320


def test_checkpoint_missing_a_key_is_refused_naming_it(reference_dir):
    state = _published_state_dict(reference_dir)
    del state["aggregator.global_blocks.7.attn.k_norm.bias"]
    with pytest.raises(WeightsMismatchError, match=r"missing 1: aggregator\.global_blocks\.7\.attn\.k_norm\.bias"):
        load_aggregator(state, PRESETS["vggt-1b"])


def test_checkpoint_with_a_misshaped_key_is_refused_naming_it(reference_dir):
    state = _published_state_dict(reference_dir)
    state["aggregator.frame_blocks.3.mlp.fc1.weight"] = torch.empty(4096, 512, device="meta")
    with pytest.raises(WeightsMismatchError, match=r"mis-shaped 1: aggregator\.frame_blocks\.3\.mlp\.fc1\.weight"):
        load_aggregator(state, PRESETS["vggt-1b"])


def test_weights_for_another_config_are_refused(tiny_weights):
    with pytest.raises(WeightsMismatchError, match="does not fit the teacher config"):
        load_aggregator(tiny_weights, PRESETS["vggt-1b"])


def test_loads_pt_and_safetensors_with_heads_and_records_sha256(tmp_path, tiny_weights, tiny_config, tiny_io):
    state = load_file(tiny_weights)
    state["depth_head.scratch.output_conv.weight"] = torch.zeros(3)
    pt_path, st_path = tmp_path / "model.pt", tmp_path / "model.safetensors"
    torch.save(state, pt_path)
    save_file(state, st_path)
    images = tiny_io["images_uint8"].float() / 255
    for path in (pt_path, st_path):
        model = load_aggregator(path, tiny_config)
        assert model.weights_sha256 == file_sha256(path)
        assert_close_to_reference(model(images)[0][-1], tiny_io["last_layer_all_tokens"])


def test_missing_weights_file_is_a_clear_error(tmp_path, tiny_config):
    with pytest.raises(TeacherError, match="teacher weights not found: .*nope.safetensors"):
        load_aggregator(tmp_path / "nope.safetensors", tiny_config)


@pytest.mark.parametrize("size", ["256x256", "480x640", "224x320"])
def test_preprocessing_equals_vggt_crop_518(reference_dir, size):
    reference = load_file(reference_dir / f"vggt_preprocess_ref_{size}.safetensors")
    ours = preprocess_frame(reference["uint8_rgb"].numpy())
    assert ours.shape == reference["vggt_crop_518"].shape
    assert (ours - reference["vggt_crop_518"]).abs().max().item() <= 1e-6
    height, width = reference["uint8_rgb"].shape[:2]
    assert crop_size(height, width) == tuple(ours.shape[1:])


def test_window_positions_repeat_the_first_frame():
    assert window_positions([0, 1, 5], 3).tolist() == [[0, 0, 0], [0, 0, 1], [3, 4, 5]]


def _small_teacher(config: VGGTConfig, **spec) -> VGGTTeacher:
    return VGGTTeacher(random_aggregator(config, seed=3), TargetSpec(**spec))


def _frames(count: int, height: int = 140, width: int = 182) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, size=(count, height, width, 3), dtype=np.uint8)


def test_window_target_is_the_last_frame_of_the_sequence(tiny_config):
    teacher = _small_teacher(tiny_config, window=2)
    frames = _frames(2)
    target = teacher.targets(frames[None])
    images = torch.stack([preprocess_frame(f) for f in frames])[None]
    outputs, start = teacher.trunk(images)
    tokens = outputs[-1][0, 1, start:]
    rows, cols = images.shape[-2] // 14, images.shape[-1] // 14
    expected = F.adaptive_avg_pool2d(tokens.T.reshape(1, -1, rows, cols), (16, 16)).flatten(2).transpose(1, 2)
    torch.testing.assert_close(target, expected)


def _pool_by_hand(grid: torch.Tensor, out_rows: int, out_cols: int) -> torch.Tensor:
    """Adaptive average pooling written out: bin i spans [floor(i*n/m), ceil((i+1)*n/m))."""
    channels, rows, cols = grid.shape
    out = torch.empty(out_rows * out_cols, channels)
    for i in range(out_rows):
        r0, r1 = (i * rows) // out_rows, -(-((i + 1) * rows) // out_rows)
        for j in range(out_cols):
            c0, c1 = (j * cols) // out_cols, -(-((j + 1) * cols) // out_cols)
            out[i * out_cols + j] = grid[:, r0:r1, c0:c1].mean(dim=(1, 2))
    return out


@pytest.mark.parametrize("grid", [(14, 14), (27, 27), (16, 16)])
def test_pooling_to_other_grids(tiny_aggregator, tiny_io, grid):
    images = tiny_io["images_uint8"].float()[:, :1] / 255
    target = VGGTTeacher(tiny_aggregator, TargetSpec(grid=grid)).encode(images)
    assert target.shape == (1, grid[0] * grid[1], 128)
    outputs, start = tiny_aggregator(images)
    patch_grid = outputs[-1][0, 0, start:].T.reshape(128, 37, 37)
    torch.testing.assert_close(target[0], _pool_by_hand(patch_grid, *grid), atol=1e-5, rtol=1e-5)


def test_a_batch_equals_frame_by_frame(tiny_config):
    teacher = _small_teacher(tiny_config, layer=0, grid=(8, 8))
    frames = _frames(3)[:, None]
    batched = teacher.targets(frames)
    one_by_one = torch.cat([teacher.targets(frames[i : i + 1]) for i in range(3)])
    assert batched.shape == (3, 64, 128)
    torch.testing.assert_close(batched, one_by_one, atol=1e-5, rtol=1e-5)


def test_layer_out_of_range_is_refused(tiny_config):
    with pytest.raises(TeacherError, match="layer 5 out of range"):
        _small_teacher(tiny_config, layer=5)


def test_image_sides_must_be_multiples_of_the_patch(tiny_aggregator):
    with pytest.raises(TeacherError, match="multiples of 14"):
        tiny_aggregator(torch.zeros(1, 1, 3, 140, 150))


def test_layer_output_equals_the_full_runs_layer_exactly(tiny_aggregator, tiny_io):
    images = tiny_io["images_uint8"].float() / 255
    outputs, _ = tiny_aggregator(images)
    for layer in (0, 1, -1, -2):
        assert torch.equal(tiny_aggregator.layer_output(images, layer), outputs[layer])
    with pytest.raises(TeacherError, match="layer 2 out of range"):
        tiny_aggregator.layer_output(images, 2)


# Published in docs/teacher.md ("On CUDA", "Precision"): the largest error over the reference's outputs, as a fraction
# of the reference's largest magnitude. Measured on the CPU (bf16 matmuls in float32 accumulation, as on CUDA):
# bf16 weights 0.0156 (tokens) and 0.0075 (pooled); CPU bf16 autocast 0.0034 and 0.0025.
PUBLISHED_BOUNDS = {"bf16": (0.02, 0.01), "bf16-autocast": (0.005, 0.004)}


@pytest.mark.parametrize("precision", ["bf16", "bf16-autocast"])
def test_bf16_error_against_the_fp32_reference_is_within_the_published_bound(
    tiny_weights, tiny_config, tiny_io, precision
):
    # A fresh aggregator: the bf16 teacher casts its aggregator in place.
    teacher = VGGTTeacher(load_aggregator(tiny_weights, tiny_config), TargetSpec(window=2), precision=precision)
    images = tiny_io["images_uint8"].float() / 255
    with torch.inference_mode(), teacher._autocast():
        tokens = teacher.trunk.layer_output(images, -1)
    assert tokens.dtype == (torch.bfloat16 if precision == "bf16" else torch.float32)
    pooled = teacher.encode(images)
    assert pooled.dtype == torch.float32
    token_bound, pooled_bound = PUBLISHED_BOUNDS[precision]
    for ours, reference, bound in (
        (tokens.float(), tiny_io["last_layer_all_tokens"], token_bound),
        (pooled, tiny_io["last_layer_patch_tokens_pooled16"][:, 1], pooled_bound),
    ):
        error = (ours - reference).abs().max() / reference.abs().max()
        assert 0 < error <= bound, error


def test_bf16_tokens_are_rotated_by_float32_angles():
    # Rounding the angles (up to 38 rad here) to bf16 first, as upstream would, puts the rotation 0.8 % (rms) off;
    # float32 tables rounded after the sine and cosine leave 0.27 %, near bf16's own 0.17 %.
    rope = RotaryPositionEmbedding2D(100)
    tables = rope.tables(token_positions(37, 37, 5, torch.device("cpu")), 64)
    assert tables.cos.dtype == torch.float32
    x = torch.randn(2, 4, 5 + 37 * 37, 64, generator=torch.Generator().manual_seed(0)).to(torch.bfloat16)
    exact = rope(x.float(), tables)
    rotated = rope(x, tables.to(torch.bfloat16))
    assert rotated.dtype == torch.bfloat16
    assert ((rotated.float() - exact).norm() / exact.norm()).item() < 0.004


def test_precision_defaults_to_fp32_on_the_cpu_and_compile_to_off(tiny_config):
    teacher = _small_teacher(tiny_config)
    assert teacher.precision == "fp32" and not teacher.compiled
    assert next(teacher.trunk.parameters()).dtype == torch.float32
    with pytest.raises(TeacherError, match="unknown teacher precision 'fp16'"):
        VGGTTeacher(random_aggregator(tiny_config), precision="fp16")


@pytest.mark.parametrize(
    ("frame_hw", "grid"),
    [((256, 256), (37, 37)), ((480, 640), (28, 37)), ((224, 320), (26, 37)), ((640, 480), (37, 37))],
)
def test_patch_grid_is_the_preprocessed_frame_in_patches(tiny_config, frame_hw, grid):
    assert patch_grid(tiny_config, frame_hw) == grid
    height, width = crop_size(*frame_hw)
    assert (height // 14, width // 14) == grid


def test_a_grid_larger_than_the_patch_grid_is_refused(tiny_config):
    with pytest.raises(TeacherError, match=r"--grid 30x30 is larger than the teacher's patch grid 28x37"):
        _small_teacher(tiny_config, grid=(30, 30)).targets(_frames(1, 480, 640)[:, None])
    with pytest.raises(TeacherError, match=r"--grid 16x38 is larger than the teacher's patch grid 37x37"):
        _small_teacher(tiny_config, grid=(16, 38)).encode(torch.zeros(1, 1, 3, 518, 518))
    assert _small_teacher(tiny_config, grid=(28, 37)).targets(_frames(1, 480, 640)[:, None]).shape == (1, 28 * 37, 128)


def test_a_patch_size_that_does_not_divide_the_crop_is_refused(tiny_config):
    config = dataclasses.replace(tiny_config, img_size=512, patch_size=16)
    with pytest.raises(TeacherError, match="518x518 crop of a 256x256 frame is not a whole number of .* 16-pixel"):
        patch_grid(config, (256, 256))


class _LiveBytes(TorchDispatchMode):
    """The largest total of tensor storages alive at once among those the operations inside it create."""

    def __init__(self) -> None:
        super().__init__()
        self.live: dict[int, list[int]] = {}  # storage -> [bytes, tensors using it]
        self.current = self.peak = 0

    def _release(self, key: int) -> None:
        entry = self.live[key]
        entry[1] -= 1
        if entry[1] == 0:
            self.current -= entry[0]
            del self.live[key]

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for tensor in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(tensor, torch.Tensor):
                storage = tensor.untyped_storage()
                key = storage._cdata
                if key not in self.live:
                    self.live[key] = [storage.nbytes(), 0]
                    self.current += storage.nbytes()
                    self.peak = max(self.peak, self.current)
                self.live[key][1] += 1
                weakref.finalize(tensor, self._release, key)
        return out


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_activation_estimate_matches_the_forward_pass_live_tensors(tiny_config, precision):
    teacher = VGGTTeacher(random_aggregator(tiny_config), TargetSpec(window=2), precision=precision)
    frames = np.ascontiguousarray(_frames(6, 518, 518).transpose(0, 3, 1, 2))
    images = torch.from_numpy(frames).reshape(3, 2, 3, 518, 518)  # uint8, as prepare gives them
    with _LiveBytes() as traced:
        teacher.encode(images)
    estimate = 6 * activation_bytes_per_frame(tiny_config, (518, 518), precision)
    # Within 1 %: the estimate leaves out what does not grow with the batch (the RoPE tables, the pooled targets).
    assert abs(estimate - traced.peak) <= 0.01 * traced.peak, (traced.peak, estimate)


def test_the_config_names_every_tensor_of_the_released_aggregator(reference_dir, tiny_config):
    rows = [line.split("\t") for line in (reference_dir / "vggt_1b_state_dict.tsv").read_text().splitlines()[1:]]
    released = {key: tuple(int(n) for n in shape.split(",") if n) for key, shape, *_ in rows if key.startswith("aggregator.")}
    assert PRESETS["vggt-1b"].tensor_shapes() == released
    with torch.device("meta"):
        model = Aggregator(tiny_config)
    assert tiny_config.tensor_shapes() == {f"aggregator.{k}": tuple(v.shape) for k, v in model.state_dict().items()}


def test_a_safetensors_checkpoint_is_checked_without_torch(tmp_path, tiny_weights, tiny_config):
    import subprocess
    import sys

    good = tmp_path / "good.safetensors"
    save_file(load_file(tiny_weights), good)
    bad = tmp_path / "bad.safetensors"
    save_file({k: v for k, v in load_file(tiny_weights).items() if "frame_blocks.1.mlp" not in k}, bad)
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_config.to_dict()))
    code = (
        "import sys\nfrom featcache.errors import WeightsMismatchError\n"
        "from featcache.teachers.registry import resolve_teacher\n"
        f"spec = resolve_teacher(config={str(config)!r}, weights={str(good)!r})\n"
        "try:\n"
        f"    resolve_teacher(config={str(config)!r}, weights={str(bad)!r})\n"
        "except WeightsMismatchError as err:\n    print(err)\n"
        "print('torch' in sys.modules, spec.weights_sha256)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert "missing 4: aggregator.frame_blocks.1.mlp.fc1.bias" in out[0]
    assert out[1] == f"False {file_sha256(good)}"
