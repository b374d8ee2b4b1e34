"""Environment workers: spawned processes, each owning one LIBERO environment at a time (rebuilt only when its next
episode is of another task), stepped in lockstep by the process that holds the policy.

The protocol is one message each way per step: ``begin`` (an episode) or ``step`` (an action) in; the frame the
policy sees next, with ``done``, out (or the error that ended the episode). A worker that dies is reported by
``receive`` as such, never waited on forever.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

import numpy as np

from glad_train.eval.errors import SimulatorError

__all__ = ["EnvWorkers", "EpisodeSpec", "Reply", "WORKER_DIED"]

WORKER_DIED = "died"
_POLL_S = 1.0


@dataclass(frozen=True)
class EpisodeSpec:
    suite: str
    task: int
    trial: int  # also the index of its init state, as UniVLA's evaluation runs them in order
    seed: int
    instruction: str
    max_steps: int

    @property
    def key(self) -> tuple[str, int, int]:
        return self.suite, self.task, self.trial


@dataclass(frozen=True)
class Reply:
    """``kind``: frame (the episode goes on), done (LIBERO's goal reached), error (an exception ended the episode),
    fatal (the simulator cannot run at all), or ``WORKER_DIED``."""

    kind: str
    frame: np.ndarray | None = None
    message: str = ""


def _worker_main(conn: Connection, env_class: type, wait_steps: int) -> None:
    """A worker's loop: its stdout is LIBERO's chatter, sent to /dev/null; one environment, kept per task."""
    sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (for the process's life)
    env: Any = None
    while True:
        try:
            command, payload = conn.recv()
        except (EOFError, KeyboardInterrupt):
            break
        if command == "stop":
            break
        try:
            if command == "begin":
                spec: EpisodeSpec = payload
                if env is None or (env.suite, env.task) != (spec.suite, spec.task):
                    if env is not None:
                        env.close()
                    env = None
                    env = env_class(spec.suite, spec.task)
                reply = Reply("frame", env.begin(spec.trial, spec.seed, wait_steps))
            else:
                frame, done = env.step(payload)
                reply = Reply("done" if done else "frame", frame)
        except SimulatorError as err:
            reply = Reply("fatal", message=str(err))
        except Exception as err:  # UniVLA's evaluation ends the episode as a failure on any exception
            lines = traceback.format_exception_only(err)
            reply = Reply("error", message=" ".join("".join(lines).split()))
        conn.send(reply)
    if env is not None:
        env.close()


class EnvWorkers:
    """``count`` spawned workers; ``send(i, command, payload)`` then ``receive(indices)`` → ``{i: Reply}``."""

    def __init__(self, count: int, env_class: type, wait_steps: int) -> None:
        context = multiprocessing.get_context("spawn")
        self.connections: list[Connection] = []
        self.processes: list[Any] = []
        for index in range(count):
            parent, child = context.Pipe()
            process = context.Process(target=_worker_main, args=(child, env_class, wait_steps), daemon=True,
                                      name=f"libero-worker-{index}")  # fmt: skip
            process.start()
            child.close()
            self.connections.append(parent)
            self.processes.append(process)
        self.dead: set[int] = set()

    @property
    def alive(self) -> list[int]:
        return [i for i in range(len(self.processes)) if i not in self.dead]

    def send(self, index: int, command: str, payload: Any = None) -> None:
        try:
            self.connections[index].send((command, payload))
        except (BrokenPipeError, ConnectionResetError, OSError):
            self.dead.add(index)

    def receive(self, indices: list[int]) -> dict[int, Reply]:
        replies: dict[int, Reply] = {i: Reply(WORKER_DIED, message=self._death(i)) for i in indices if i in self.dead}
        waiting = {self.connections[i]: i for i in indices if i not in self.dead}
        while waiting:
            for conn in wait(list(waiting), timeout=_POLL_S):
                index = waiting.pop(conn)
                try:
                    replies[index] = conn.recv()
                except (EOFError, ConnectionResetError, OSError):
                    self.dead.add(index)
                    replies[index] = Reply(WORKER_DIED, message=self._death(index))
            for conn, index in list(waiting.items()):
                if not self.processes[index].is_alive() and not conn.poll():
                    del waiting[conn]
                    self.dead.add(index)
                    replies[index] = Reply(WORKER_DIED, message=self._death(index))
        return replies

    def _death(self, index: int) -> str:
        process = self.processes[index]
        process.join(timeout=5)
        return f"environment worker {index} (pid {process.pid}) died (exit code {process.exitcode})"

    def close(self) -> None:
        for index in self.alive:
            self.send(index, "stop")
        for process in self.processes:
            process.join(timeout=30)
            if process.is_alive():
                process.kill()
                process.join()
