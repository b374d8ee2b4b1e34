"""Verification is shard tasks: run by an executor (featcache run's cluster, or threads here), reported in store
order whatever finished first, a failed task reported as an unchecked shard, never as a passed one."""

from __future__ import annotations

from featcache.runner.executors import InProcess
from featcache.store import open_store
from featcache.verify import verify_store
from tests.reliability.conftest import TOP, WRIST, run_extract


class Backwards(InProcess):
    """Runs the tasks one at a time, last unit first, and makes the task of one shard fail."""

    def __init__(self, failing: tuple[str, int]) -> None:
        super().__init__(1)
        self.failing, self.seen = failing, []

    def run(self, task, job, units, stop_early):
        for unit in reversed(units):
            self.seen.append((task.__name__, unit.camera, unit.shard))
            try:
                if (unit.camera, unit.shard) == self.failing:
                    raise ConnectionError("the worker went away")
                yield unit, task(job, unit)
            except Exception as err:
                yield unit, err


def test_verification_runs_as_tasks_of_the_executor_given(dataset, tiny_teacher, tmp_path):
    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    executor = Backwards(failing=(WRIST, 0))
    report = verify_store(out, array="features", executor=executor)
    shards = open_store(out).layout.num_shards
    assert sorted(executor.seen) == sorted(("check_shard", c, s) for c in (TOP, WRIST) for s in range(shards))
    assert report.shards_checked == 2 * shards and not report.ok
    assert report.problems == [f"shard 0 of {WRIST}: not checked (ConnectionError: the worker went away)"]
    assert [(r.camera, r.shard) for r in report.passed] == [(TOP, s) for s in range(shards)] + [
        (WRIST, s) for s in range(1, shards)]  # store order
    assert verify_store(out, array="features").ok  # in threads of this process, every shard


def test_recompute_takes_distinct_frames_at_most_the_stores_and_refuses_an_unbounded_count(dataset, tiny_teacher,
                                                                                           monkeypatch, tmp_path):  # fmt: skip
    import pytest
    from click.testing import CliRunner

    from featcache.cli import main
    from featcache.errors import BadInputError
    from featcache.teachers.registry import spec_from_provenance

    out = tmp_path / "s.zarr"
    run_extract(dataset, tiny_teacher, out)
    frames = open_store(out).num_frames * 2  # two cameras
    decoded = []
    recipe = type(spec_from_provenance(open_store(out).provenance.teacher.to_dict()))
    original = recipe.decode

    def counted(self, source, camera, start, stop):
        decoded.append((camera, start))
        return original(self, source, camera, start, stop)

    monkeypatch.setattr(recipe, "decode", counted)
    report = verify_store(out, recompute=frames + 4, array="features")
    assert report.ok and report.recomputed == frames and len(set(decoded)) == len(decoded) == frames
    with pytest.raises(BadInputError, match="at most 100000, got 1000000"):
        verify_store(out, recompute=1_000_000, array="features")
    refused = CliRunner().invoke(main, ["verify", str(out), "--recompute", "1000000"])
    assert refused.exit_code == 2 and "1000000 is not in the range 1<=x<=100000" in refused.output
