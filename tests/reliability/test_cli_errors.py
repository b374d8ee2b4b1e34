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
        (["inspect", "/no/store.zarr"], 1, "/no/store.zarr: no such folder (give the path of a store featcache made)"),
        (["verify", "/no/store.zarr"], 1, "/no/store.zarr: no such folder (give the path of a store featcache made)"),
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


@pytest.mark.parametrize(("device", "message"), [
    ("gpu", "--device must be cpu, cuda or cuda:N, got 'gpu'"),
    ("cuda:7", "--device cuda:7: "),
])  # fmt: skip
def test_verify_checks_its_device_as_extract_does(device, message, tmp_path):
    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    result = CliRunner().invoke(main, ["verify", str(tmp_path), "--device", device])
    assert result.exit_code == 2 and message in result.output, result.output


def test_verify_shows_its_progress_per_array_and_shard_on_stderr_and_prints_json_on_stdout(sample_dataset,
                                                                                         tiny_teacher, tmp_path):  # fmt: skip
    import json

    from tests.reliability.conftest import TOP, run_extract

    out = tmp_path / "s.zarr"
    summary = run_extract(sample_dataset, tiny_teacher, out).to_dict()
    assert summary["array"] == "features" and summary["teacher"] == "vggt-tiny"
    assert summary["dataset_frames"] == 19 and summary["camera_rows"] == summary["frames"] == 2 * 19
    assert len(summary["cameras"]) == 2
    result = CliRunner().invoke(main, ["--log-format", "text", "verify", str(out), "--recompute", "2"])
    assert result.exit_code == 0 and json.loads(result.stdout)["ok"], result.output
    assert "verify: " in result.stderr and "features array, 10 shards to check" in result.stderr
    assert f"features array: shard 0 of {TOP} passed" in result.stderr and "(10 of 10)" in result.stderr
    assert "features array: frame" in result.stderr and "recomputed" in result.stderr
