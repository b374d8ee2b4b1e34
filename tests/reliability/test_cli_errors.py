"""Invalid options and paths give one-line errors, never tracebacks; --debug shows them."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import FeatcacheError


def invoke(*args: str):
    return CliRunner().invoke(main, list(args))


@pytest.mark.parametrize(
    ("args", "code", "fragment"),
    [
        (["extract", "--root", "/nonexistent/ds", "--random-init", "--out", "s.zarr"], 2, "dataset folder not found: /nonexistent/ds"),
        (["extract", "--dataset", "droid", "--random-init", "--out", "s.zarr"], 2, "unknown dataset preset 'droid'"),
        (["extract", "--teacher", "vggt-9b", "--random-init", "--root", ".", "--out", "s.zarr"], 2, "unknown teacher 'vggt-9b'"),
        (["extract", "--teacher-config", "/no/config.json", "--random-init", "--root", ".", "--out", "s"], 2, "teacher config not found: /no/config.json"),
        (["extract", "--teacher-weights", "/no/model.pt", "--root", ".", "--out", "s"], 2, "teacher weights not found: /no/model.pt"),
        # A missing file named as --help's example is: a file, not a hub repository to try for half a minute.
        (["extract", "--teacher-weights", "VGGT-1B/model.safetensors", "--root", ".", "--out", "s"], 2,
         "teacher weights not found: VGGT-1B/model.safetensors (no such file)"),
        (["extract", "--teacher", "vggt-9b", "--random-init", "--root", ".", "--out", "s.zarr"], 2,
         "known: vggt-1b, vggt-tiny, pi3, pi3-tiny, univla-lam, univla-lam-tiny"),
        (["extract", "--random-init", "--window", "0", "--root", ".", "--out", "s"], 2, "window must be >= 1"),
        (["extract", "--random-init", "--layer", "40", "--root", ".", "--out", "s"], 2, "--layer 40 out of range"),
        (["extract", "--random-init", "--root", "."], 2, "Missing option '--out'"),
        (["extract", "--random-init", "--root", ".", "--out", "s", "--workers", "x"], 2, "'x' is not a valid integer"),
        (["inspect", "/no/store.zarr"], 1, "/no/store.zarr is not a Zarr v3 store"),
        (["verify", "/no/store.zarr"], 1, "/no/store.zarr is not a Zarr v3 store"),
        (["run", "/no/job.toml"], 2, "job spec not found: /no/job.toml"),
    ],
)
def test_bad_invocations_are_one_line(args, code, fragment, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = invoke(*args)
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    assert fragment in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(errors) == 1


def test_debug_shows_the_traceback(tmp_path):
    result = invoke("--debug", "inspect", str(tmp_path / "none.zarr"))
    assert result.exit_code != 0 and isinstance(result.exception, FeatcacheError)
