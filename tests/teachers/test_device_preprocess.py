"""--preprocess device: frames cross to the teacher's device as uint8 and are resized there, with the very values of
the CPU path, so a store is the same whichever side resized its frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from featcache.errors import TeacherError
from featcache.store import open_store
from featcache.teachers.registry import resolve_teacher
from tests.reliability.conftest import run_extract


@pytest.mark.parametrize("name", ["vggt-tiny", "pi3-tiny"])
def test_device_resize_gives_the_cpu_path_s_inputs_and_targets(name):
    frames = np.random.default_rng(0).integers(0, 256, (3, 1, 60, 80, 3), dtype=np.uint8)
    on_cpu = resolve_teacher(name, random_init=True, grid=(4, 4)).build()
    on_device = resolve_teacher(name, random_init=True, grid=(4, 4), preprocess="device").build()
    cpu_inputs = on_cpu.prepare(frames)
    device_inputs = on_device.prepare(frames)
    assert device_inputs.shape == frames.shape  # nothing resized before the device
    resized = on_device.resize_on_device(device_inputs.reshape(3, 60, 80, 3)).reshape(cpu_inputs.shape)
    assert torch.equal(resized, cpu_inputs)
    assert torch.equal(on_device.encode(device_inputs), on_cpu.encode(cpu_inputs))


def test_a_store_made_either_way_is_the_same_store(sample_dataset, tmp_path):
    """Not part of the identity: a store extracted with CPU resizing resumes and verifies with device resizing,
    and both hold the same bytes."""
    cpu, device = tmp_path / "cpu.zarr", tmp_path / "device.zarr"
    run_extract(sample_dataset, resolve_teacher("vggt-tiny", random_init=True, grid=(4, 4)), cpu)
    teacher = resolve_teacher("vggt-tiny", random_init=True, grid=(4, 4), preprocess="device")
    run_extract(sample_dataset, teacher, device)
    resumed = run_extract(sample_dataset, teacher, cpu)
    assert resumed.shards_done == 0 and resumed.frames == 0  # the same identity: nothing to recompute
    for camera in open_store(cpu).cameras:
        frames = np.arange(open_store(cpu).layout.num_frames)
        np.testing.assert_array_equal(open_store(cpu).targets(camera, frames), open_store(device).targets(camera, frames))


def test_the_latent_action_model_refuses_it():
    with pytest.raises(TeacherError, match="--preprocess apply to VGGT teachers"):
        resolve_teacher("univla-lam-tiny", random_init=True, preprocess="device")
