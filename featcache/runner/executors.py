"""Where shard tasks run: in this process, or on a dask.distributed cluster. One interface, one error policy:
whatever a task raises (a featcache error, CUDA out of memory, a bug, a lost worker) is that task's outcome, and
the run goes on to summarise; only an interrupt (Ctrl-C) stops it at once.

A task is a module-level function ``task(job, unit)`` (extraction's ``run_unit``, verification's ``check_shard``):
dask sends it to the workers by name, with the job and the unit."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from typing import Any, Protocol

from featcache.errors import BadInputError
from featcache.options import DEFAULT_WORKER_FAILURES
from featcache.runner.plan import ShardUnit

__all__ = ["Executor", "InProcess", "DaskExecutor", "Outcome", "Task"]

Task = Callable[[Any, ShardUnit], Any]
Outcome = tuple[ShardUnit, Any]  # the task's result, or the Exception it raised
log = logging.getLogger("featcache")


class Executor(Protocol):
    def run(self, task: Task, job: Any, units: list[ShardUnit], stop_early: Callable[[], bool]) -> Iterator[Outcome]:
        """Each unit's result or error, in the order they finish; nothing new starts once ``stop_early()``."""
        ...


class InProcess:
    """Tasks in threads of this process, ``threads`` at a time: while one runs the teacher, others decode and
    prepare their frames or write their shards (the teacher itself runs one batch at a time)."""

    def __init__(self, threads: int = 1) -> None:
        self.threads = threads

    def run(self, task: Task, job: Any, units: list[ShardUnit], stop_early: Callable[[], bool]) -> Iterator[Outcome]:
        pending = iter(units)
        with ThreadPoolExecutor(self.threads, thread_name_prefix="featcache-task") as pool:
            running: dict[Future, ShardUnit] = {}

            def submit_next() -> None:
                unit = next(pending, None)
                if unit is not None and not stop_early():
                    running[pool.submit(task, job, unit)] = unit

            try:
                for _ in range(self.threads):
                    submit_next()
                while running:
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for future in done:
                        unit = running.pop(future)
                        error = future.exception()
                        if error is not None and not isinstance(error, Exception):
                            raise error  # an interrupt: stop now (tasks already running finish their shard)
                        yield unit, error if error is not None else future.result()
                        submit_next()
            finally:
                pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """A LocalCluster of ``workers`` processes with ``threads`` task threads each, or an existing cluster at
    ``scheduler``; bounded tasks in flight (by default two per task thread)."""

    def __init__(
        self, workers: int, threads: int, scheduler: str | None, max_in_flight: int | None, worker_failures: int
    ) -> None:
        self.workers, self.threads, self.scheduler = workers, threads, scheduler
        self.max_in_flight, self.worker_failures = max_in_flight, worker_failures

    def torch_threads(self) -> int | None:
        """Local worker processes share the cores; a remote cluster's workers keep their own settings."""
        return None if self.scheduler else max(1, (os.cpu_count() or 1) // self.workers)

    def _check_failures_allowed(self, client: Any) -> None:
        """A joined cluster's scheduler decides how often a task may lose its worker; refuse asking for another
        number rather than pretend it holds."""
        allowed = client.run_on_scheduler(_allowed_failures)
        if self.worker_failures is not None and self.worker_failures != allowed:
            client.close()
            raise BadInputError(
                f"cluster.worker_failures = {self.worker_failures}, but the scheduler at {self.scheduler} allows "
                f"{allowed} (its distributed.scheduler.allowed-failures, set where the scheduler runs); leave "
                "worker_failures unset, or set it to the scheduler's value"
            )
        log.info("cluster: the scheduler at %s lets a task lose its worker %d times", self.scheduler, allowed)

    def run(self, task: Task, job: Any, units: list[ShardUnit], stop_early: Callable[[], bool]) -> Iterator[Outcome]:
        import dask
        from distributed import Client, LocalCluster, as_completed

        # Importing distributed configures its loggers at INFO; its start-up chatter is not the user's business.
        logging.getLogger("distributed").setLevel(logging.WARNING)
        failures = DEFAULT_WORKER_FAILURES if self.worker_failures is None else self.worker_failures
        # Read by the scheduler when it starts: it holds for a cluster started here, not for one joined.
        with dask.config.set({"distributed.scheduler.allowed-failures": failures}):
            if self.scheduler:
                cluster, client = None, Client(self.scheduler, timeout="30s")
                self._check_failures_allowed(client)
                slots = max(sum(client.nthreads().values()), 1)
            else:
                cluster = LocalCluster(
                    n_workers=self.workers, threads_per_worker=self.threads, processes=True, dashboard_address=":0",
                    silence_logs=logging.ERROR,
                )  # fmt: skip
                client, slots = Client(cluster), self.workers * self.threads
        try:
            pending = iter(units)
            by_key: dict[str, ShardUnit] = {}
            # Keys name the job too (its store, teacher, dataset): two runs sharing a scheduler never share a task,
            # and so never take each other's results for their own shards.
            job_token = dask.base.tokenize(job)

            def submit_next() -> Any:
                unit = next(pending, None)
                if unit is None or stop_early():
                    return None
                key = f"{task.__name__}-{job_token}-{unit.key}"
                by_key[key] = unit
                return client.submit(task, job, unit, key=key)

            initial = [f for f in (submit_next() for _ in range(self.max_in_flight or 2 * slots)) if f is not None]
            flow = as_completed(initial)
            for future in flow:
                unit = by_key.pop(future.key)
                try:
                    yield unit, future.result()
                except Exception as err:  # a task's own error, or KilledWorker after repeated worker deaths
                    yield unit, err
                future.release()
                following = submit_next()
                if following is not None:
                    flow.add(following)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()


def _allowed_failures(dask_scheduler: Any) -> int:
    return dask_scheduler.allowed_failures
