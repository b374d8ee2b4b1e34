"""``glad-train eval --scheduler ADDRESS``: episodes as tasks on a dask cluster (the one the extraction uses), each
dask worker process with its own policy copy and its own LIBERO environment, kept across its tasks.

An episode runs there as in the lockstep loop, alone in its policy's batch: the same seed, init state and steps,
so its outcome is the one a local run gives (up to the batched float sums' order). A task whose worker dies is
rerun by dask on another (its ``distributed.scheduler.allowed-failures``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from glad_train.eval.errors import SimulatorError
from glad_train.eval.workers import EpisodeSpec

__all__ = ["EpisodeOutcome", "PolicySettings", "run_episode"]


@dataclass(frozen=True)
class PolicySettings:
    """What a worker's policy copy is loaded with (hashable: one copy per worker process and settings)."""

    export: str
    device: str
    precision: str
    center_crop: bool
    greedy: bool
    latent_reading: str
    suite: str  # whose statistics the copy defaults to (each episode passes its own)


@dataclass(frozen=True)
class EpisodeOutcome:
    success: bool
    steps: int
    seconds: float
    error: str | None
    frames: list[np.ndarray] | None  # the policy images, when the run keeps videos


_POLICIES: dict[PolicySettings, Any] = {}
_ENVS: dict[str, Any] = {}


def _policy(settings: PolicySettings) -> Any:
    if settings not in _POLICIES:
        from glad_train.eval.policy import LiberoPolicy

        _POLICIES.clear()  # one copy per process: another run's settings replace it
        _POLICIES[settings] = LiberoPolicy.load(settings.export, settings.device, settings.precision,
                                                center_crop=settings.center_crop, greedy=settings.greedy,
                                                latent_reading=settings.latent_reading,
                                                suite=settings.suite)  # fmt: skip
    return _POLICIES[settings]


def _env(env_class: type, spec: EpisodeSpec) -> Any:
    env = _ENVS.get("env")
    if env is None or type(env) is not env_class or (env.suite, env.task) != (spec.suite, spec.task):
        if env is not None:
            env.close()
        _ENVS["env"] = env = env_class(spec.suite, spec.task)
    return env


def run_episode(settings: PolicySettings, statistics: Any, env_class: type, spec: EpisodeSpec, wait: int,
                keep_frames: bool) -> EpisodeOutcome:
    """One episode on this worker: ``begin``, then one policy call and one env step per step until done, an
    exception (a failure, as UniVLA's evaluation counts it) or ``spec.max_steps``."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    started = time.monotonic()
    policy = _policy(settings)
    policy.start(0, spec.seed, statistics)
    frames: list[np.ndarray] = []
    steps, done, error = 0, False, None
    try:
        frame = _env(env_class, spec).begin(spec.trial, spec.seed, wait)
        while steps < spec.max_steps and not done:
            action = policy.act([frame], [spec.instruction], slots=[0])[0]
            if keep_frames:
                frames.append(policy.last_images[0])
            steps += 1
            frame, done = _ENVS["env"].step(action)
    except SimulatorError:
        raise
    except Exception as err:  # noqa: BLE001 (the episode's failure, recorded with its error)
        error = " ".join(f"{type(err).__name__}: {err}".split())
    return EpisodeOutcome(done, steps, time.monotonic() - started, error, frames if keep_frames else None)
