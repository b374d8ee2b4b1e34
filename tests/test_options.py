"""The extraction options are defined once: the Python API, `featcache extract` and job specs agree."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from featcache.cli import main
from featcache.errors import BadInputError
from featcache.jobs import load_job_spec
from featcache.options import ExtractOptions, SourceOptions, TeacherOptions, VerifyOptions, parse_grid


@pytest.fixture
def captured(monkeypatch):
    """What `featcache extract` hands the Python API, instead of running it."""
    import featcache.runner
    import featcache.teachers.registry

    seen = {}
    monkeypatch.setattr(SourceOptions, "resolve", lambda self: seen.setdefault("source", self))
    monkeypatch.setattr(featcache.teachers.registry, "resolve_teacher", lambda options: seen.setdefault("teacher", options))

    def extract(source, teacher, options):
        seen["extract"] = options
        raise SystemExit(0)

    monkeypatch.setattr(featcache.runner, "extract", extract)
    return seen


def test_the_command_line_runs_with_the_api_defaults(captured, tmp_path):
    result = CliRunner().invoke(main, ["extract", "--root", "ds", "--out", str(tmp_path / "s.zarr")])
    assert result.exit_code == 0, result.output
    assert captured["source"] == SourceOptions(root="ds") and captured["teacher"] == TeacherOptions()
    assert captured["extract"] == ExtractOptions(out=str(tmp_path / "s.zarr"))


def test_a_job_spec_and_the_command_line_with_the_same_settings_agree(captured, tmp_path):
    spec = tmp_path / "job.toml"
    spec.write_text(
        '[source]\nroot = "ds"\ncameras = ["a", "b"]\n'
        '[teacher]\nname = "vggt-tiny"\nrandom_init = true\nseed = 3\ngrid = [4, 4]\nlayer = 0\nwindow = 2\n'
        '[store]\npath = "s.zarr"\nframes_per_shard = 8\ncompressor = "zstd"\n'
        '[cluster]\nworkers = 0\nbatch_size = 2\nthreads_per_worker = 1\n'
        '[errors]\non_error = "skip-episode"\n'
    )
    loaded = load_job_spec(spec)
    args = ["extract", "--root", str(tmp_path / "ds"), "--camera", "a", "--camera", "b", "--teacher", "vggt-tiny",
            "--random-init", "--seed", "3", "--grid", "4x4", "--layer", "0", "--window", "2", "--out",
            str(tmp_path / "s.zarr"), "--frames-per-shard", "8", "--compressor", "zstd", "--workers", "0",
            "--batch-size", "2", "--threads-per-worker", "1", "--on-error", "skip-episode"]  # fmt: skip
    assert CliRunner().invoke(main, args).exit_code == 0
    assert captured["source"] == loaded.source and captured["teacher"] == loaded.teacher
    assert captured["extract"] == loaded.extract


def test_an_empty_job_spec_has_the_api_defaults(tmp_path):
    spec = tmp_path / "job.toml"
    spec.write_text('[store]\npath = "s.zarr"\n')
    loaded = load_job_spec(spec)
    assert loaded.source == SourceOptions() and loaded.teacher == TeacherOptions() and loaded.verify == VerifyOptions()
    assert loaded.extract == ExtractOptions(out=str(tmp_path / "s.zarr"))


def test_spec_values_are_checked_like_options(tmp_path):
    spec = tmp_path / "job.toml"
    spec.write_text('[store]\npath = "s.zarr"\nframes_per_shard = 0\n')
    with pytest.raises(BadInputError, match=r"job.toml: --frames-per-shard must be >= 1, got 0"):
        load_job_spec(spec)


@pytest.mark.parametrize(("value", "grid"), [("16x16", (16, 16)), ("8", (8, 8)), ([4, 6], (4, 6))])
def test_grids_parse_from_text_or_lists(value, grid):
    assert parse_grid(value) == grid


def test_a_bad_grid_is_named():
    with pytest.raises(BadInputError, match="--grid '0x4'"):
        parse_grid("0x4")


def test_every_precision_the_cli_offers_builds_a_teacher(tiny_teacher):
    from featcache.teachers.vggt import VGGTTeacher

    result = CliRunner().invoke(main, ["extract", "--out", "x.zarr", "--precision", "fp16"])
    offered = result.output.split("fp16' is not one of ")[1].split(".")[0]
    choices = [c.strip(" '") for c in offered.split(",")]
    assert result.exit_code == 2 and choices == ["fp32", "bf16-autocast", "bf16"]
    for precision in choices:
        assert VGGTTeacher(tiny_teacher.build().trunk, tiny_teacher.target, precision=precision).precision == precision
