"""The evaluation's image path and action path against UniVLA's own (TensorFlow) evaluation on real LIBERO frames."""

from __future__ import annotations

import numpy as np
import pytest
from safetensors.numpy import load_file

from glad_train.eval import ActionEnsemble, policy_image
from tests.conftest import REFERENCE_DIR


@pytest.fixture(scope="module")
def images():
    return load_file(REFERENCE_DIR / "libero_eval_images_ref_a.safetensors")


@pytest.mark.parametrize(("center_crop", "expected"), [(False, "policy_image_uint8"),
                                                        (True, "policy_image_center_crop_uint8")])  # fmt: skip
def test_the_policy_image_is_tensorflow_s(images, center_crop, expected):
    """Rotation, JPEG round trip, Lanczos-3 resize (and the crop) on four real renders: within a rounding of
    TensorFlow's values (the issue's bound: 0.05 of 255 on average, 1 at most)."""
    for frame, reference in zip(images["agentview_uint8"], images[expected], strict=True):
        ours = policy_image(frame, center_crop=center_crop)
        assert ours.shape == (224, 224, 3) and ours.dtype == np.uint8
        difference = np.abs(ours.astype(int) - reference.astype(int))
        assert difference.max() <= 1 and difference.mean() <= 0.001


def test_a_frame_of_another_type_is_refused():
    with pytest.raises(ValueError, match=r"uint8 frame, got float32 \[256, 256, 3\]"):
        policy_image(np.zeros((256, 256, 3), np.float32))


def test_ensembling_and_the_gripper_are_univla_s():
    reference = load_file(REFERENCE_DIR / "libero_eval_decoder_ref_a.safetensors")
    ensemble = ActionEnsemble(12, q01=reference["q01"], q99=reference["q99"], mask=reference["mask"])
    episode = None
    for step, chunk in enumerate(reference["chunks"]):
        if reference["episode"][step] != episode:
            ensemble.reset()
            episode = reference["episode"][step]
        action = ensemble.add(chunk)
        np.testing.assert_allclose(ensemble.ensembled, reference["ensembled_action"][step], rtol=0, atol=1e-6)
        np.testing.assert_allclose(action, reference["env_action"][step], rtol=0, atol=1e-6)


def test_a_chunk_of_another_shape_is_refused():
    ensemble = ActionEnsemble(12, q01=np.zeros(7), q99=np.ones(7), mask=np.ones(7, bool))
    with pytest.raises(ValueError, match=r"expected a \[12, 7\] chunk, got \[8, 7\]"):
        ensemble.add(np.zeros((8, 7)))
