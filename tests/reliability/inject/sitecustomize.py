"""Fault injection for the reliability tests, loaded only by the processes they start (via PYTHONPATH), or imported
by name (``pause_at_shard_writes``).

FEATCACHE_TEST_PAUSE_S + FEATCACHE_TEST_MARKER_DIR: pause at the two moments of a shard write that matter (its
bytes staged in a ``.partial`` file, and written but not yet recorded), leaving a marker file while paused, so a
test can SIGKILL the process exactly there.
FEATCACHE_TEST_KILL_ONCE=PATH: the first task to run, in any process, creates PATH and kills its own process.
"""

import os

_PAUSE = float(os.environ.get("FEATCACHE_TEST_PAUSE_S", "0"))
_MARKERS = os.environ.get("FEATCACHE_TEST_MARKER_DIR")
_KILL_ONCE = os.environ.get("FEATCACHE_TEST_KILL_ONCE")


def pause_at_shard_writes(pause_s, markers):
    """Pause ``pause_s`` at both moments of every shard write, with a marker file in ``markers`` while paused (also
    called by tests/reliability/test_crash.py in the processes it forks, which never read this file at start-up)."""
    import threading
    import time
    from pathlib import Path

    import featcache.store.writer as writer

    original_move = writer._replace_into_place
    original_record = writer.write_json_atomic

    def paused(phase, call):
        marker = Path(markers) / f"{phase}.{os.getpid()}-{threading.get_ident()}"  # tasks run in threads
        marker.write_text(phase)
        time.sleep(pause_s)
        marker.unlink(missing_ok=True)  # the test clears the markers after each kill
        return call()

    def move_slowly(temp, path):
        return paused("partial", lambda: original_move(temp, path))

    def record_slowly(path, data):
        if path.name.endswith(".next.json"):  # a pending record: the bytes are still in their .partial file
            return original_record(path, data)
        return paused("unrecorded", lambda: original_record(path, data))

    writer._replace_into_place = move_slowly
    writer.write_json_atomic = record_slowly


if _PAUSE and _MARKERS:
    pause_at_shard_writes(_PAUSE, _MARKERS)

if _KILL_ONCE:
    import signal

    import featcache.runner.task as task

    original_run_unit = task.run_unit

    def run_unit_or_die(job, unit):
        try:
            os.close(os.open(_KILL_ONCE, os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            return original_run_unit(job, unit)
        os.kill(os.getpid(), signal.SIGKILL)

    task.run_unit = run_unit_or_die
