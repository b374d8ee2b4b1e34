"""LiberoPolicy: a batched, KV-cached step equals a direct computation with the project's model (UniVLA's forward
without a cache, one episode at a time, the decoder and the ensembling); the export's checks."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from glad_train.eval import ActionEnsemble, LiberoPolicy, policy_image
from glad_train.eval.errors import EvalConfigError
from glad_train.eval.export import read_export
from glad_train.model.univla import pixel_values

INSTRUCTIONS = ["put the bowl on the plate", "Open the top drawer of the cabinet and put the bowl inside."]


def recorded_frames(steps: int, count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    return [rng.integers(0, 256, (count, 256, 256, 3), dtype=np.uint8) for _ in range(steps)]


def favour_latent_actions(policy: LiberoPolicy) -> None:
    """Scale the <ACT_k> rows of the tiny model's output layer, so that it generates latent actions (and the
    history path runs) where random weights would pick any of its 576 ids."""
    head = policy.model.language_model.get_output_embeddings().weight
    with torch.no_grad():
        head[list(policy.tokenizer.act_ids)] *= 40


def direct_chunk(policy: LiberoPolicy, image: np.ndarray, instruction: str, history: tuple[int, ...],
                 reading: str) -> tuple[np.ndarray, tuple[int, ...]]:
    """One episode's step with ``UniVLA.forward`` on the whole sequence each time (no cache, no padding), greedy."""
    model, tokenizer = policy.model, policy.tokenizer
    pixels = pixel_values(torch.from_numpy(image[None]).permute(0, 3, 1, 2))
    ids = tokenizer.prompt_ids(instruction, history)
    generated = []
    with torch.no_grad():
        for _ in range(4):
            out = model(torch.tensor([ids + generated]), pixel_values=pixels)
            generated.append(int(out.logits[0, -1].argmax()))
        sequence = ids + generated[: 3 if reading == "evaluation" else 4]
        states = model(torch.tensor([sequence]), pixel_values=pixels, output_hidden_states=True).hidden_states[-1]
        chunk = policy.decoder(states[:, -4:].float(), states[:, : model.num_patches].float())
    first = tokenizer.act_ids[0]
    codes = tuple(t - first for t in generated if 0 <= t - first < 16)[-4:]
    return chunk[0].double().numpy(), codes


@pytest.mark.parametrize("reading", ["evaluation", "training-consistent"])
def test_a_batched_step_is_the_direct_computation(tiny_export, reading):
    policy = LiberoPolicy.load(tiny_export, greedy=True, latent_reading=reading, suite="libero_spatial")
    favour_latent_actions(policy)
    stats = policy.statistics
    policy.reset([1, 2])
    ensembles = [ActionEnsemble(12, q01=stats.q01, q99=stats.q99, mask=stats.mask) for _ in INSTRUCTIONS]
    histories: list[tuple[int, ...]] = [(), ()]
    used_history = False
    for frames in recorded_frames(3, 2):
        actions = policy.act(frames, INSTRUCTIONS)
        for episode, (frame, text) in enumerate(zip(frames, INSTRUCTIONS, strict=True)):
            chunk, histories[episode] = direct_chunk(policy, policy_image(frame), text, histories[episode], reading)
            expected = ensembles[episode].add(chunk)
            np.testing.assert_allclose(actions[episode], expected, atol=1e-5)
            assert policy.episodes[episode].history == histories[episode]
            used_history |= bool(histories[episode])
    assert used_history


def test_an_episode_acts_the_same_alone_or_in_a_batch(tiny_export):
    """Sampled (UniVLA's temperature and top-p): its own generator, so its tokens and actions do not depend on
    the episodes beside it."""
    policy = LiberoPolicy.load(tiny_export, suite="libero_spatial")
    favour_latent_actions(policy)
    frames = recorded_frames(2, 2)
    policy.reset([11, 12])
    together = [policy.act(f, INSTRUCTIONS) for f in frames]
    codes_together = [e.codes for e in policy.episodes]
    policy.reset([12])
    alone = [policy.act(f[1:], INSTRUCTIONS[1:]) for f in frames]
    np.testing.assert_allclose(np.stack([a[1] for a in together]), np.stack([a[0] for a in alone]), atol=1e-5)
    assert policy.episodes[0].codes == codes_together[1]


def test_the_export_is_checked(tiny_export, tmp_path):
    export = read_export(tiny_export)
    assert not export.trained_with_augmentation  # the tiny preset trains without UniVLA's augmentation
    assert export.statistics_for("libero_spatial_swap", "libero_spatial").key == "libero_spatial"
    broken = tmp_path / "export"
    shutil.copytree(tiny_export, broken)
    statistics = json.loads((broken / "dataset_statistics.json").read_text())
    (broken / "dataset_statistics.json").write_text(json.dumps(statistics | {"other": statistics["libero_spatial"]}))
    with pytest.raises(EvalConfigError, match="none for libero_goal"):
        read_export(broken).statistics_for("libero_goal", "libero_goal")
    (broken / "action_decoder.pt").unlink()
    with pytest.raises(EvalConfigError, match="lacks action_decoder.pt"):
        read_export(broken)
