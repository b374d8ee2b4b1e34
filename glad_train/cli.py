"""The ``glad-train`` command: a thin layer over ``glad_train.pretrain`` and ``glad_train.posttrain``."""

from __future__ import annotations

import json
from typing import Any

import click

from featcache import FeatcacheError, __version__, click_options, configure_logging, log_format_option, reported
from glad_train.config import PosttrainConfig, PretrainConfig
from glad_train.eval.command import eval_command, serve_command

__all__ = ["main"]


@click.group()
@click.version_option(__version__, prog_name="glad-train")
@log_format_option(" (featcache's format)")
def main(log_format: str) -> None:
    """Train a student VLA with the GLaD objective from cached teacher targets."""
    configure_logging(log_format)


# glad_train's own errors are FeatcacheErrors too, with featcache's exit codes (2: bad input).
_reported = reported((FeatcacheError,))


def _run(config_class: type, recipe: str, options: dict[str, Any]) -> None:
    """Check the options, run the recipe, print its one JSON result (rank 0)."""
    config = config_class(**options)
    config.check_paths()
    import glad_train.train as train  # torch: only once the options are known to be good

    result = getattr(train, recipe)(config)
    if result.rank != 0:  # one result per run, not one per process
        return
    # stdout holds the result alone, one JSON object (for jq and schedulers); the progress is on stderr, in logs.
    click.echo(json.dumps(result.to_dict(), indent=2))


@main.command()
@click_options(PretrainConfig)
@_reported
def pretrain(**options: Any) -> None:
    """GLaD pretraining: action CE plus distillation of cached teacher features; the teacher never runs.

    \b
    Example:
      glad-train pretrain --cache store.zarr --steps 200 --batch-size 8 --out runs/tiny
      torchrun --nproc-per-node 8 -m glad_train pretrain --cache store.zarr --preset univla-7b \\
        --init-from univla-7b/ --tokenizer llama2-tokenizer/ \\
        --optim-preset paper --strategy fsdp --activation-checkpointing --batch-size 32 --out runs/7b
    """
    _run(PretrainConfig, "pretrain", options)


@main.command()
@click_options(PosttrainConfig)
@_reported
def posttrain(**options: Any) -> None:
    """GLaD post-training (LIBERO): LoRA on the student, UniVLA's action decoder and the alignment head trained in
    full, on the store's features and latent actions (window 12) beside the dataset's images and actions.

    \b
    Example:
      glad-train posttrain --cache libero_spatial.zarr --init-from runs/pretrain/checkpoints/step_00048000 \
        --steps 30000 --batch-size 8 --grad-accum 2 --save-every 10000 --out runs/libero_spatial
    """
    _run(PosttrainConfig, "posttrain", options)


main.add_command(eval_command)
main.add_command(serve_command)

if __name__ == "__main__":
    main()
