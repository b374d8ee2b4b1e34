"""The command line: exit codes, messages and files, through click's CliRunner."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from featcache.cli import main

COMMANDS = ["extract", "datasets", "inspect", "verify", "sample-dataset", "run"]


def invoke(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command):
    result = invoke(command, "--help")
    assert result.exit_code == 0 and "Usage:" in result.output


def test_datasets_lists_the_presets():
    result = invoke("datasets")
    assert result.exit_code == 0
    assert "bridge" in result.output and "HuggingFaceVLA/libero" in result.output


@pytest.fixture(scope="module")
def cli_store(sample_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "store.zarr"
    summary = out.with_suffix(".json")
    result = invoke(
        "extract", "--root", str(sample_dataset), "--teacher", "vggt-tiny", "--random-init", "--grid", "4x4",
        "--out", str(out), "--summary", str(summary), "--frames-per-shard", "8",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads(summary.read_text())["shards_done"] == 6
    return out


def test_extract_prints_the_summary(cli_store):
    printed = json.loads(invoke("inspect", str(cli_store), "--json").output)["arrays"]
    assert list(printed) == ["features"]
    assert printed["features"]["status"]["complete"] is True
    assert printed["features"]["provenance"]["teacher"]["name"] == "vggt-tiny"


def test_inspect_draws_a_png(cli_store, tmp_path):
    png = tmp_path / "preview.png"
    result = invoke("inspect", str(cli_store), "--png", str(png), "--frames", "3", "--json")
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(result.output)["png"] == str(png)  # stdout is the JSON alone, the picture named in it


def test_inspect_summarises_for_a_person(cli_store):
    lines = invoke("inspect", str(cli_store)).output.splitlines()
    assert lines[0].startswith("features: [") and "float16 per camera" in lines[0]
    assert "random weights (seed " in lines[1] and "not a real teacher" in lines[1]
    assert any(line.startswith("  published: ") for line in lines) and len(lines) < 12


def test_verify_passes_a_good_store_and_recomputes(cli_store):
    result = invoke("verify", str(cli_store), "--recompute", "3")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["ok"] and list(report["arrays"]) == ["features"]
    assert report["arrays"]["features"]["recomputed"] == 3 and report["arrays"]["features"]["shards_checked"] == 6


def test_verify_fails_a_corrupted_store(cli_store, tmp_path):
    import shutil

    copy = tmp_path / "copy.zarr"
    shutil.copytree(cli_store, copy)
    shard = next(copy.glob("observation.images.top/features/c/1/0/0"))
    shard.write_bytes(shard.read_bytes()[:-7] + b"corrupt")
    result = invoke("verify", str(copy))
    assert result.exit_code == 1
    assert "fails its checksum" in result.output


def test_extract_with_an_unknown_camera_is_one_line_and_exit_1(sample_dataset, tmp_path):
    result = invoke(
        "extract", "--root", str(sample_dataset), "--camera", "observation.images.side", "--random-init",
        "--teacher", "vggt-tiny", "--out", str(tmp_path / "s.zarr"),
    )  # fmt: skip
    assert result.exit_code == 2
    assert result.output.startswith("Error: unknown camera observation.images.side")
    assert "Traceback" not in result.output
    assert not (tmp_path / "s.zarr").exists()


def test_extract_without_weights_says_how(sample_dataset, tmp_path):
    result = invoke("extract", "--root", str(sample_dataset), "--out", str(tmp_path / "s.zarr"))
    assert result.exit_code == 2 and "--teacher-weights" in result.output


def test_bad_grid_is_a_usage_error(sample_dataset, tmp_path):
    result = invoke("extract", "--root", str(sample_dataset), "--random-init", "--grid", "big", "--out", "x")
    assert result.exit_code == 2 and "expected ROWSxCOLS" in result.output


def test_sample_dataset_writes_a_lerobot_dataset(tmp_path):
    result = invoke("sample-dataset", str(tmp_path / "ds"), "--episodes", "2", "--image-size", "48x64")
    assert result.exit_code == 0, result.output
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2


def test_json_log_lines_for_schedulers():
    import logging

    from featcache.logs import JsonLinesFormatter

    record = logging.LogRecord("featcache", logging.WARNING, __file__, 1, "taking over %s", ("a lock",), None)
    line = json.loads(JsonLinesFormatter().format(record))
    assert line["level"] == "WARNING" and line["logger"] == "featcache" and line["message"] == "taking over a lock"
    assert line["time"].endswith("+00:00")
