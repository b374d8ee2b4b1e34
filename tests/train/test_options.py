"""One options model: `glad-train pretrain` parses into PretrainConfig with its defaults and choices, and refuses
bad paths before anything heavy is imported."""

from __future__ import annotations

from dataclasses import fields

import pytest
from click.testing import CliRunner

from glad_train.cli import pretrain
from featcache.cli_options import choices_of, type_hints
from glad_train.config import PretrainConfig
from glad_train.errors import ConfigError


def test_parsing_nothing_gives_the_dataclass_defaults():
    params = pretrain.make_context("pretrain", ["--cache", "store.zarr"]).params
    assert PretrainConfig(**params) == PretrainConfig(cache="store.zarr")


def test_choices_come_from_the_annotations_and_bind_the_python_api_too():
    schedule = next(f for f in fields(PretrainConfig) if f.name == "schedule")
    hint = type_hints(PretrainConfig)["schedule"]
    assert choices_of(schedule, hint) == ("cosine", "constant", "step")  # `Schedule | None`
    result = CliRunner().invoke(pretrain, ["--cache", "x", "--preset", "huge"])
    assert result.exit_code == 2 and "'huge' is not one of 'tiny', 'univla-7b'" in result.output
    with pytest.raises(ConfigError, match="--preset must be one of tiny, univla-7b, got 'huge'"):
        PretrainConfig(cache="x", preset="huge")
    assert PretrainConfig(cache="x", schedule=None).schedule is None


def test_bad_paths_are_refused_before_torch_is_imported(tmp_path):
    import subprocess
    import sys

    (tmp_path / "empty").mkdir()
    code = (
        "import sys\nfrom click.testing import CliRunner\nfrom glad_train.cli import main\n"
        "for args in (['--cache', '/no/store'], ['--cache', '.', '--tokenizer', '/no/tok'],\n"
        f"             ['--cache', '.', '--tokenizer', {str(tmp_path / 'empty')!r}]):\n"
        "    result = CliRunner().invoke(main, ['pretrain', *args])\n"
        "    print(result.exit_code, result.output.strip())\n"
        "print('torch' in sys.modules)"
    )
    lines = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           cwd=tmp_path).stdout.splitlines()  # fmt: skip
    assert lines[0] == "2 Error: --cache /no/store: no such folder"
    assert lines[1].startswith("2 Error: --tokenizer /no/tok: no such folder (a local LLaMA-2 tokenizer folder")
    assert lines[2] == f"2 Error: --tokenizer {tmp_path / 'empty'} holds no tokenizer.json or tokenizer.model: not a " \
                       "tokenizer folder"
    assert lines[3] == "False"


def test_posttrain_help_lists_only_options_post_training_accepts():
    from glad_train.cli import main

    shown = CliRunner().invoke(main, ["posttrain", "--help"]).output
    for refused in ("--align-layer", "--fusion", "--freeze-vision", "--actions "):
        assert refused not in shown
    assert "--no-align" in shown and "continuous actions the" in " ".join(shown.split())
    assert "--align-layer" in CliRunner().invoke(main, ["pretrain", "--help"]).output


def test_pretrain_help_names_no_column_a_published_dataset_lacks():
    from glad_train.cli import main

    assert "latent_action " not in CliRunner().invoke(main, ["pretrain", "--help"]).output
    from pathlib import Path

    assert "--action-column latent_action" not in (Path(__file__).parents[2] / "docs" / "training.md").read_text()
