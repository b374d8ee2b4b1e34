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


@pytest.mark.parametrize(("args", "message"), [
    (["--frames-per-shard", str(2**63 - 1)], f"--frames-per-shard must be <= 65536, got {2**63 - 1}"),
    (["--seed", str(2**64)], f"--seed must be <= {2**63 - 1}, got {2**64}"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--batch-size", str(10**9)], f"--batch-size must be <= 4096, got {10**9}"),
    (["--workers", str(10**6)], f"--workers must be <= 1024, got {10**6}"),
    (["--threads-per-worker", str(10**6)], f"--threads-per-worker must be <= 256, got {10**6}"),
    (["--window", str(2**31)], f"--window must be <= 1024, got {2**31}"),
    (["--grid", "100000x4"], "--grid '100000x4': at most 1024 rows and columns"),
])  # fmt: skip
def test_integers_past_their_range_are_one_line_exit_2_before_any_store(sample_dataset, tmp_path, args, message):
    store = tmp_path / "s.zarr"
    result = CliRunner().invoke(main, ["extract", "--root", str(sample_dataset), "--teacher", "vggt-tiny",
                                       "--random-init", "--grid", "4x4", "--out", str(store), *args])  # fmt: skip
    assert result.exit_code == 2 and message in result.output, result.output
    assert not store.exists() and "Traceback" not in result.output


def test_the_python_api_checks_the_same_bounds():
    with pytest.raises(BadInputError, match=f"--frames-per-shard must be <= 65536, got {2**63 - 1}"):
        ExtractOptions(out="s.zarr", frames_per_shard=2**63 - 1)
    with pytest.raises(BadInputError, match="cluster.worker_failures must be <= 1000, got 1000000"):
        ExtractOptions(out="s.zarr", worker_failures=10**6)
    with pytest.raises(BadInputError, match="--workers must be a whole number, got True"):
        ExtractOptions(out="s.zarr", workers=True)
    with pytest.raises(BadInputError, match=f"--seed must be <= {2**63 - 1}, got {2**64}"):
        TeacherOptions(seed=2**64)
    assert ExtractOptions(out="s.zarr", frames_per_shard=65536, workers=0).frames_per_shard == 65536


def test_extract_help_names_every_dataset_preset_and_each_teachers_weights():
    from featcache.sources import dataset_presets
    from featcache.teachers.kinds import TEACHER_KINDS

    result = CliRunner().invoke(main, ["extract", "--help"], terminal_width=10_000, max_content_width=10_000)
    lines = {line.split()[0]: line for line in result.output.splitlines() if line.strip().startswith("--")}
    assert all(name in lines["--dataset"] for name in dataset_presets())
    assert "bridge-oxe" in lines["--dataset"] and "libero-10-rlds" in lines["--dataset"]
    assert all(kind.weights_hint in lines["--teacher-weights"] for kind in TEACHER_KINDS.values())
