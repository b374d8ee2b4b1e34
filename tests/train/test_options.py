"""One options model: `glad-train pretrain`'s options are PretrainConfig's fields, flag for flag, default for default."""

from __future__ import annotations

from dataclasses import MISSING, fields

import click
import pytest
from click.testing import CliRunner

from glad_train.cli import pretrain
from glad_train.config import PretrainConfig, _choices, _hints
from glad_train.errors import ConfigError


def _options() -> dict[str, click.Option]:
    return {param.name: param for param in pretrain.params if isinstance(param, click.Option)}


def test_every_flagged_field_is_an_option_with_its_default_and_vice_versa():
    flagged = {f.name: f for f in fields(PretrainConfig) if f.metadata.get("flag")}
    options = _options()
    assert options.keys() == flagged.keys()
    assert [p.name for p in pretrain.params] == list(flagged)  # nothing but the fields' options, in field order
    hints = _hints(PretrainConfig)
    for name, f in flagged.items():
        option = options[name]
        assert option.opts + option.secondary_opts == f.metadata["flag"].split("/"), name
        assert option.help == f.metadata["help"], name
        if f.default is MISSING:
            assert option.required, name
        else:
            assert not option.required and option.default == f.default, name
        choices = _choices(hints[name])
        assert (tuple(option.type.choices) if isinstance(option.type, click.Choice) else ()) == choices, name


def test_parsing_nothing_gives_the_dataclass_defaults():
    params = pretrain.make_context("pretrain", ["--cache", "store.zarr"]).params
    assert PretrainConfig(**params) == PretrainConfig(cache="store.zarr")


def test_choices_come_from_the_annotations_and_bind_the_python_api_too():
    assert _choices(_hints(PretrainConfig)["schedule"]) == ("cosine", "constant")  # `Schedule | None`
    result = CliRunner().invoke(pretrain, ["--cache", "x", "--preset", "huge"])
    assert result.exit_code == 2 and "'huge' is not one of 'tiny', 'univla-7b'" in result.output
    with pytest.raises(ConfigError, match="--preset must be one of tiny, univla-7b, got 'huge'"):
        PretrainConfig(cache="x", preset="huge")
    assert PretrainConfig(cache="x", schedule=None).schedule is None
