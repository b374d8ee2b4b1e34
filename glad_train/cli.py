"""The ``glad-train`` command: a thin layer over ``glad_train.pretrain``."""

from __future__ import annotations

import json
from typing import Any

import click

from featcache import __version__
from featcache.errors import BadInputError, FeatcacheError
from featcache.logs import configure_logging
from glad_train.config import PretrainConfig, click_options
from glad_train.errors import ConfigError

__all__ = ["main"]


@click.group()
@click.version_option(__version__, prog_name="glad-train")
@click.option(
    "--log-format", type=click.Choice(["auto", "text", "json"]), default="auto", show_default=True,
    help="Log lines on stderr: auto is text on a terminal, JSON lines otherwise (featcache's format).",
)  # fmt: skip
def main(log_format: str) -> None:
    """Train a student VLA with the GLaD objective from cached teacher targets."""
    configure_logging(log_format)


@main.command()
@click_options(PretrainConfig)
def pretrain(**options: Any) -> None:
    """GLaD pretraining: action CE plus distillation of cached teacher features; the teacher never runs.

    \b
    Example:
      glad-train pretrain --cache store.zarr --steps 200 --batch-size 8 --out runs/tiny
      torchrun --nproc-per-node 8 -m glad_train pretrain --cache store.zarr --preset univla-7b \\
        --init-from univla-7b/ --tokenizer llama2-tokenizer/ --action-column latent_action \\
        --optim-preset paper --strategy fsdp --activation-checkpointing --batch-size 32 --out runs/7b
    """
    try:
        config = PretrainConfig(**options)
        config.check_paths()
        from glad_train.train import pretrain as run_pretrain  # torch: only once the options are known to be good

        result = run_pretrain(config)
    except FeatcacheError as err:  # glad_train's own errors are FeatcacheErrors too
        failure = click.ClickException(str(err))
        failure.exit_code = 2 if isinstance(err, ConfigError | BadInputError) else 1  # 2: bad input, as featcache
        raise failure from err
    if result.rank != 0:  # one result per run, not one per process
        return
    # stdout holds the result alone, one JSON object (for jq and schedulers); the progress is on stderr, in logs.
    click.echo(json.dumps(result.to_dict(), indent=2))


if __name__ == "__main__":
    main()
