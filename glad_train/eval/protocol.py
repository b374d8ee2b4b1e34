"""UniVLA's LIBERO evaluation protocol in numbers and names (``run_libero_eval.py``): what ``glad-train eval``'s
options default to and may choose. Light on purpose: the command line reads it before torch is imported."""

from __future__ import annotations

__all__ = ["LATENT_READINGS", "NUM_STEPS_WAIT", "PRECISIONS", "TRIALS", "UNIVLA_SEED", "VIDEO_MODES"]

UNIVLA_SEED = 7  # python, numpy and torch, as UniVLA seeds its whole run
TRIALS = 50  # episodes per task, init states 0..49 in order
NUM_STEPS_WAIT = 10  # no-op steps before the policy's first, while the objects settle
# Which last-layer states the decoder reads as the four latent actions:
# evaluation: UniVLA's evaluation, the sequence's last four (the prompt's last position and the first three generated
#   tokens: the states that predicted the four codes; generation never runs the model on the fourth);
# training-consistent: the states at the four codes' own positions, as UniVLA's and this project's post-training
#   read them (one more forward step).
LATENT_READINGS = ("evaluation", "training-consistent")
PRECISIONS = ("auto", "bf16", "fp32")  # auto: bf16 on CUDA, as UniVLA runs it; fp32 on the CPU
VIDEO_MODES = ("none", "failures", "all")
