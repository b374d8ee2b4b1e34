"""The ``glad-train`` command: a thin layer over ``glad_train.pretrain``."""

from __future__ import annotations

import json
from typing import Any

import click

from featcache import __version__
from featcache.errors import FeatcacheError
from featcache.logs import configure_logging
from glad_train.config import PretrainConfig, click_options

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
    from glad_train.train import pretrain as run_pretrain

    try:
        result = run_pretrain(PretrainConfig(**options))
    except FeatcacheError as err:  # glad_train's own errors are FeatcacheErrors too
        raise click.ClickException(str(err)) from err
    if result.rank != 0:  # one summary per run, not one per process
        return
    if not result.history:
        click.echo(f"nothing to do: the run is at step {result.steps} of {options['steps']}")
        return
    final = result.final
    click.echo(
        f"step {result.steps}: loss {final['loss']:.4f} (action CE {final['action_ce']:.4f}, "
        f"distill {final['distill']:.4f}), {result.samples_per_s:.1f} samples/s"
    )
    for record in result.validation[-1:]:
        click.echo(f"validation: loss {record['loss']:.4f} (action CE {record['action_ce']:.4f}, "
                   f"distill {record['distill']:.4f})")
    click.echo(json.dumps({"checkpoint": result.checkpoint, "metrics": result.metrics_path,
                           "loss_curve": result.curve_path}))


if __name__ == "__main__":
    main()
