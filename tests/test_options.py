"""The extraction options are defined once: the Python API, `featcache extract` and job specs agree."""

from __future__ import annotations

from dataclasses import MISSING, fields

import click
import pytest

from featcache.cli import main
from featcache.errors import BadInputError
from featcache.jobs import load_job_spec
from featcache.jobs.spec import spec_keys
from featcache.options import ExtractOptions, SourceOptions, TeacherOptions, VerifyOptions, parse_grid

CLASSES = (SourceOptions, TeacherOptions, ExtractOptions)


def cli_defaults() -> dict[str, object]:
    command = main.commands["extract"]
    context = click.Context(command)
    return {p.name: p.get_default(context) for p in command.params if isinstance(p, click.Option)}


def test_every_flagged_option_is_on_the_command_line_with_its_default():
    on_cli = cli_defaults()
    flagged = {f.name: f for cls in CLASSES for f in fields(cls) if f.metadata.get("flag")}
    assert set(on_cli) == set(flagged)
    for name, f in flagged.items():
        default = None if f.default is MISSING else f.default
        if name == "grid":
            default = "x".join(map(str, default))
        if f.metadata.get("required"):
            continue
        assert on_cli[name] == default, name


def test_an_empty_job_spec_has_the_api_defaults(tmp_path):
    spec = tmp_path / "job.toml"
    spec.write_text('[store]\npath = "s.zarr"\n')
    loaded = load_job_spec(spec)
    assert loaded.source == SourceOptions() and loaded.teacher == TeacherOptions() and loaded.verify == VerifyOptions()
    assert loaded.extract == ExtractOptions(out=str(tmp_path / "s.zarr"))


def test_every_spec_key_is_an_option_field():
    keys = spec_keys()
    assert ("store", "path") in keys and ("cluster", "workers") in keys and ("errors", "on_error") in keys
    sectioned = {(f.metadata["section"], f.metadata.get("key", f.name)) for cls in (*CLASSES, VerifyOptions)
                 for f in fields(cls) if f.metadata.get("section")}  # fmt: skip
    assert set(keys) == sectioned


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
    from click.testing import CliRunner

    from featcache.teachers.vggt import VGGTTeacher

    result = CliRunner().invoke(main, ["extract", "--out", "x.zarr", "--precision", "fp16"])
    offered = result.output.split("fp16' is not one of ")[1].split(".")[0]
    choices = [c.strip(" '") for c in offered.split(",")]
    assert result.exit_code == 2 and choices == ["fp32", "bf16-autocast", "bf16"]
    for precision in choices:
        assert VGGTTeacher(tiny_teacher.build().aggregator, tiny_teacher.target, precision=precision).precision == precision
