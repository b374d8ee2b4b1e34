"""``glad-train eval``'s options (torch-free: checked before anything heavy is imported)."""

from __future__ import annotations

import json
from typing import Any

import click

from featcache import BadInputError, FeatcacheError
from glad_train.errors import ConfigError
from glad_train.eval.protocol import LATENT_READINGS, NUM_STEPS_WAIT, PRECISIONS, TRIALS, UNIVLA_SEED, VIDEO_MODES
from glad_train.eval.suites import SUITES

__all__ = ["eval_command", "serve_command"]


def _fail(err: FeatcacheError) -> click.ClickException:
    failure = click.ClickException(str(err))
    failure.exit_code = 2 if isinstance(err, ConfigError | BadInputError) else 1
    return failure


def _tasks(value: str | None) -> list[int] | None:
    if value is None:
        return None
    try:
        return [int(part) for part in value.split(",") if part.strip()]
    except ValueError:
        raise click.BadParameter(f"task indices separated by commas (e.g. 0,3), got {value!r}") from None


@click.command(name="eval")
@click.option("--export", required=True, metavar="DIR", help="A post-trained export (a posttrain checkpoint folder).")
@click.option("--suite", "suites", multiple=True, default=("libero_spatial",), show_default=True, metavar="SUITE",
              help=f"Repeat or separate with commas: {', '.join(SUITES)}.")
@click.option("--tasks", metavar="I,J", help="Task indices of each suite (default: all).")
@click.option("--trials", default=TRIALS, show_default=True, help="Episodes per task (init states 0..N-1).")
@click.option("--seed", default=UNIVLA_SEED, show_default=True, help="The run's seed (UniVLA's 7).")
@click.option("--max-steps", type=int, help="Policy steps per episode (default: the suite's, as UniVLA's).")
@click.option("--num-steps-wait", default=NUM_STEPS_WAIT, show_default=True, help="No-op steps first.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
              help="auto: bf16 on CUDA (as UniVLA runs it), fp32 on the CPU.")
@click.option("--workers", default=1, show_default=True, help="Environment processes stepped in lockstep.")
@click.option("--video", type=click.Choice(VIDEO_MODES), default="none", show_default=True,
              help="Rollout videos (OUT/videos, mp4).")
@click.option("--out", default="eval-output", show_default=True, metavar="DIR",
              help="episodes.jsonl, results.json, results.png; a rerun resumes.")
@click.option("--center-crop/--no-center-crop", default=None,
              help="UniVLA's centre crop (default: when the export trained with augmentation).")
@click.option("--greedy", is_flag=True, help="Argmax latent tokens instead of UniVLA's sampling.")
@click.option("--latent-reading", type=click.Choice(LATENT_READINGS), default="evaluation", show_default=True,
              help="evaluation: the states UniVLA's evaluation decodes; training-consistent: those training reads.")
@click.option("--scheduler", metavar="ADDRESS", help="A dask scheduler (tcp://host:8786): each episode a task on "
              "its workers, each worker with its own policy copy (default: --workers processes here).")
@click.option("--progress/--no-progress", default=None, help="A progress bar (default: on a terminal).")
def eval_command(**options: Any) -> None:
    """Run a post-trained policy in LIBERO (and LIBERO-PRO) by UniVLA's evaluation protocol, offline.

    \b
    Example:
      glad-train eval --export runs/libero_spatial/checkpoints/step_00030000 --suite libero_spatial \\
        --device cuda --workers 8 --video failures --out eval/libero_spatial
    """
    options["tasks"] = _tasks(options["tasks"])
    try:
        from glad_train.eval.run import EvalOptions, evaluate

        result = evaluate(EvalOptions(**options))
    except FeatcacheError as err:
        raise _fail(err) from err
    from glad_train.eval.results import table

    click.echo(table(result.results))
    click.echo(json.dumps({"out": result.out, "average": result.results["average"], "ran": result.ran,
                           "kept": result.kept}))  # fmt: skip


@click.command(name="serve")
@click.option("--export", required=True, metavar="DIR", help="A post-trained export (a posttrain checkpoint folder).")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", default=8000, show_default=True, help="Port (openpi's clients default to 8000).")
@click.option("--suite", default=None, metavar="SUITE", help="Whose dataset statistics unnormalise the actions "
              "(default: the export's only key).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True)
@click.option("--center-crop/--no-center-crop", default=None,
              help="UniVLA's centre crop (default: when the export trained with augmentation).")
@click.option("--greedy", is_flag=True, help="Argmax latent tokens instead of UniVLA's sampling.")
@click.option("--latent-reading", type=click.Choice(LATENT_READINGS), default="evaluation", show_default=True)
@click.option("--seed", default=UNIVLA_SEED, show_default=True, help="Seed of each episode's sampling.")
def serve_command(export: str, host: str, port: int, suite: str | None, device: str, precision: str,
                  center_crop: bool | None, greedy: bool, latent_reading: str, seed: int) -> None:
    """Serve the policy over openpi's websocket protocol (msgpack, numpy arrays): one episode per connection, one
    action per request (clients run with replan_steps=1), the raw environment frame in.

    \b
    Example:
      glad-train serve --export runs/libero_spatial/checkpoints/step_00030000 --suite libero_spatial --port 8000
    """
    try:
        from glad_train.eval.policy import LiberoPolicy
        from glad_train.eval.server import PolicyServer

        policy = LiberoPolicy.load(export, device, precision, center_crop=center_crop, greedy=greedy,
                                   latent_reading=latent_reading, suite=suite)  # fmt: skip
    except FeatcacheError as err:
        raise _fail(err) from err
    except ImportError as err:
        raise click.ClickException(f"glad-train serve needs {err.name}: pip install 'glad-featcache[serve]'") from err
    PolicyServer(policy, seed).serve(host, port)
