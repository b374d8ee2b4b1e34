"""The ``featcache`` command: a thin click layer over the Python API."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from featcache import __version__
from featcache.arrays import ARRAY_KINDS, FEATURES
from featcache.cli_options import click_options, log_format_option, reported
from featcache.errors import BadInputError, FeatcacheError, StoreError
from featcache.logs import configure_logging
from featcache.options import (
    TARGET_DTYPES,
    VERIFY_LEVELS,
    ExtractOptions,
    SourceOptions,
    TeacherOptions,
    VerifyOptions,
    parse_grid,
)
from featcache.store.records import MAX_RECOMPUTE_FRAMES
from featcache.teachers.kinds import TEACHER_KINDS


def _grid(value: str) -> tuple[int, int]:
    try:
        return parse_grid(value)
    except FeatcacheError as err:
        raise click.BadParameter(str(err)) from None


@click.group(help="Offline teacher targets for GLaD distillation, each teacher's in its own array: "
             + ", ".join(f"{kind.name} ({kind.array})" for kind in TEACHER_KINDS.values()) + ".")
@click.version_option(__version__, prog_name="featcache")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@log_format_option()
def main(debug: bool, log_format: str) -> None:
    configure_logging(log_format)


@main.command()
@click_options(SourceOptions, TeacherOptions, ExtractOptions)
@reported()
def extract(**params: Any) -> None:
    """Compute teacher targets for every frame of a dataset into a Zarr store; a rerun resumes.

    Example: featcache extract --dataset libero --teacher-weights VGGT-1B/model.safetensors --out libero.zarr
    """
    from featcache.runner import ExtractFailed
    from featcache.runner import extract as run_extract
    from featcache.teachers.registry import resolve_teacher

    options = ExtractOptions.from_params(params)
    source_options = SourceOptions.from_params(params)
    teacher = resolve_teacher(source_options.teacher_defaults(TeacherOptions.from_params(params)))
    source = source_options.resolve()
    try:
        summary = run_extract(source, teacher, options)
    except ExtractFailed as err:
        click.echo(json.dumps(err.summary.to_dict(), indent=2))
        raise
    click.echo(json.dumps(summary.to_dict(), indent=2))


@main.command()
def datasets() -> None:
    """List the dataset presets."""
    from featcache.sources import dataset_presets

    for preset in dataset_presets().values():
        where = preset.repo_id or f"(a local {preset.format.upper()} folder: --rlds)"
        version = preset.version or preset.format
        frames = f"{preset.frames:,} frames" if preset.frames else "frames: ?"
        click.echo(f"{preset.name:20s} {where:54s} {version}  {preset.fps:g} fps  {preset.episodes:,} episodes  "
                   f"{frames}  --lam-window {preset.lam_window}")
        click.echo(f"{'':20s} camera: {', '.join(preset.cameras)}; {preset.description}")


def _arrays_of(store: str, array: str | None) -> list[str]:
    """``array``, or every array the store holds."""
    from featcache.store import open_store
    from featcache.store.provenance import known_arrays
    from featcache.store.reader import read_provenance

    if not Path(store).exists():
        raise StoreError(f"{store}: no such folder (give the path of a store featcache made)")
    held = sorted(known_arrays(read_provenance(Path(store))[1]))
    if array and array not in held:
        open_store(store, array=array)  # raises, naming the arrays it holds
    return [array] if array else held


_ARRAY_OPTION = click.option("--array", type=click.Choice(list(ARRAY_KINDS)),
                             help="One array of the store (default: every array it holds).")  # fmt: skip


@main.command()
@click.argument("store", type=click.Path())
@_ARRAY_OPTION
@click.option("--png", type=click.Path(dir_okay=False), help="Draw a few frames beside their features' PCA.")
@click.option("--frames", default=4, show_default=True, type=click.IntRange(min=1), help="Frames in the --png picture.")
@click.option("--camera", help="Camera for --png (default: the first).")
@click.option("--json", "as_json", is_flag=True, help="Print the provenance and status of each array as one JSON "
              "object (for jq and scripts) instead of a summary.")  # fmt: skip
@click.option("--stats-frames", default=16, show_default=True, type=click.IntRange(min=0),
              help="Recorded frames per camera the statistics are computed on (0: none).")  # fmt: skip
@reported()
def inspect(store: str, array: str | None, png: str | None, frames: int, camera: str | None, as_json: bool,
            stats_frames: int) -> None:  # fmt: skip
    """Provenance, completeness, sizes and row statistics of each array of a store (the statistics compare runs and
    teachers: token norm, channel mean and spread, the first principal components' share of the variance; for
    latent actions, the codes used)."""
    from featcache.statistics import array_statistics, is_patch_array
    from featcache.store import open_store

    opened = {name: open_store(store, array=name) for name in _arrays_of(store, array)}
    drawn = None
    if png:
        from featcache.preview import render_preview

        drawable = [name for name, s in opened.items() if is_patch_array(s)]
        if not drawable:
            what = f"--array {array} has no picture" if array else "the store holds no such array"
            raise BadInputError(f"--png draws an array of patch features beside its frames; {what}")
        chosen = FEATURES if FEATURES in drawable else drawable[0]
        drawn = str(render_preview(opened[chosen], png, frames=frames, camera=camera))
    statistics = {name: {c: array_statistics(s, c, stats_frames) for c in s.cameras} if stats_frames else {}
                  for name, s in opened.items()}  # fmt: skip
    if as_json:
        described = {name: {"provenance": s.provenance.to_dict(), "status": s.summary(),
                            "statistics": statistics[name]} for name, s in opened.items()}  # fmt: skip
        click.echo(json.dumps({"arrays": described, "png": drawn}, indent=2))
        return
    for name, opened_array in opened.items():
        click.echo(_summary_text(name, opened_array))
        for camera_name, described in statistics[name].items():
            click.echo(f"  {camera_name} statistics: {_statistics_text(described)}")
    if drawn:
        click.echo(f"preview: {drawn}")


def _statistics_text(described: dict) -> str:
    if not described["frames"]:
        return "no frame written yet"
    if "codes_used" in described:
        return f"{described['frames']} frames: {described['codes_used']} codes used, {described['entropy_bits']:.2f} bits"
    norm, mean, spread = described["token_norm"], described["channel_mean"], described["channel_std"]
    pca = ", ".join(f"{v:.1%}" for v in described["pca_variance"])
    return (f"{described['frames']} frames: token norm {norm['mean']:.3g} ± {norm['std']:.2g}; channel mean "
            f"{mean['mean']:.3g} (spread {mean['std']:.2g}); channel std {spread['mean']:.3g} "
            f"[{spread['min']:.2g}, {spread['max']:.2g}]; PCA 1-3: {pca} of the variance")


def _summary_text(name: str, store: Any) -> str:
    """A few lines a person reads: what the array holds, what made it, how complete and published it is."""
    provenance, status = store.provenance, store.summary()
    teacher, layout = provenance.teacher, provenance.layout
    made_by = f"{teacher.name}, " + (f"weights sha256 {teacher.weights_sha256[:12]}…" if teacher.real_teacher
                                     else f"random weights (seed {teacher.random_init_seed}): not a real teacher")
    params = ", ".join(f"{k} {v}" for k, v in teacher.params.items() if k != "preprocessing")
    published = provenance.published
    stored = (f" (stored as {layout.dtype} {layout.encoding.stored_as}, served as {layout.kind.dtype})"
              if layout.encoding.stored_as else "")  # fmt: skip
    lines = [
        f"{name}: [{layout.num_frames}, {', '.join(map(str, layout.row_shape))}] {layout.dtype}{stored} per camera, "
        f"{layout.frames_per_shard} frames per shard, compressor {layout.compressor}",
        f"  teacher: {made_by}; {params}",
        f"  dataset: {provenance.dataset.repo_id or provenance.dataset.root}, {provenance.dataset.num_episodes} "
        f"episodes, {provenance.dataset.num_frames} frames",
        "  published: " + (f"{published.num_frames} frames of {published.num_episodes} episodes at "
                           f"{published.published_at}" if published else "not yet (readers are served nothing)"),
    ]  # fmt: skip
    for camera, done in status["cameras"].items():
        lines.append(f"  {camera}: {done['shards_done']}/{done['shards_total']} shards, {done['frames_done']}/"
                     f"{done['frames_total']} frames, {done['bytes'] / 2**20:.1f} MiB")
    if provenance.quarantine:
        lines.append(f"  quarantined: {', '.join(f'{q.camera} episode {q.episode}' for q in provenance.quarantine)}")
    return "\n".join(lines)


@main.command()
@click.argument("store", type=click.Path())
@_ARRAY_OPTION
@click.option("--level", type=click.Choice(VERIFY_LEVELS[1:]), default=VerifyOptions.level, show_default=True,
              help="checksums: every shard's bytes against its record, its rows valid; recompute: also --recompute "
              "random frames recomputed with the teacher and compared.")  # fmt: skip
@click.option("--recompute", type=click.IntRange(min=1, max=MAX_RECOMPUTE_FRAMES), default=VerifyOptions.recompute, show_default=True,
              help="Frames recomputed at --level recompute (giving it implies that level).")  # fmt: skip
@click.option("--seed", default=0, show_default=True, help="Seed choosing the --recompute frames.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--content", is_flag=True,
              help="Also re-hash every dataset file the store's rows were decoded from (extract's and run's content "
              "check trusts a file whose size and modification time are unchanged).")  # fmt: skip
@click.option("--root", type=click.Path(file_okay=False),
              help="The dataset's folder for --recompute and --content, if it moved.")  # fmt: skip
@click.pass_context
@reported()
def verify(ctx: click.Context, store: str, array: str | None, level: str, recompute: int, seed: int, device: str,
           content: bool, root: str | None) -> None:  # fmt: skip
    """Check every shard of each array: recorded complete, bytes matching the checksum, rows valid (no NaN/Inf)."""
    from featcache.runner.run import check_device
    from featcache.verify import verify_store

    check_device(ExtractOptions(out=store, device=device))  # the device --recompute runs the teacher on
    if ctx.get_parameter_source("recompute") is click.core.ParameterSource.COMMANDLINE:
        level = "recompute"
    frames = VerifyOptions(level=level, recompute=recompute).recompute_frames
    reports = [
        verify_store(store, recompute=frames, seed=seed, device=device, root=root, array=name, content=content)
        for name in _arrays_of(store, array)
    ]
    ok = all(report.ok for report in reports)
    click.echo(json.dumps({"ok": ok, "arrays": {r.array: r.to_dict() for r in reports}}, indent=2))
    if not ok:
        failed = next(report for report in reports if not report.ok)
        raise click.ClickException(f"store {store} failed verification: {failed.problems[0]}; {_repair(failed)}")


@main.command()
@click.argument("store", type=click.Path(exists=True, file_okay=False))
@click.option("--target-dtype", type=click.Choice(TARGET_DTYPES), required=True,
              help="How the new store holds the array's rows (int8: half the bytes of float16).")  # fmt: skip
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="The new store (resumed where a conversion was cut short).")  # fmt: skip
@click.option("--array", type=click.Choice(list(ARRAY_KINDS)), default=FEATURES, show_default=True,
              help="The array re-encoded; the store's others are carried as they are.")  # fmt: skip
@reported()
def convert(store: str, target_dtype: str, out: str, array: str) -> None:
    """Re-encode a finished store's array into a new store, without the teacher (locked, resumable, published only
    when whole)."""
    from featcache.convert import convert_store

    click.echo(json.dumps(convert_store(store, out, target_dtype, array=array).to_dict(), indent=2))


def _repair(report) -> str:
    """The command that repairs what ``verify`` found."""
    if report.damaged:
        return ("rerun the featcache extract that made it (same options) or featcache run SPEC: either recomputes "
                "the shards whose bytes fail their checksums")
    return "rerun the featcache extract that made it (same options): it finishes and checks the store"


@main.command("sample-dataset")
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--episodes", default=4, show_default=True, help="Episodes to write (>= 1).")
@click.option("--image-size", default="96x128", show_default=True, help="HEIGHTxWIDTH of each camera.")
@click.option("--seed", default=0, show_default=True)
@click.option("--image-camera", is_flag=True, help="Store the wrist camera as PNG images instead of video (LeRobot).")
@click.option("--format", "layout", type=click.Choice(["lerobot-v3.0", "lerobot-v2.1", "lerobot-v2.0", "rlds"]),
              default="lerobot-v3.0", show_default=True,
              help="The layout to write: each one featcache reads (rlds: extract it with --rlds).")  # fmt: skip
@reported()
def sample_dataset(out: str, episodes: int, image_size: str, seed: int, image_camera: bool, layout: str) -> None:
    """Write a small dataset of rendered tabletop scenes (two cameras), in any layout featcache reads."""
    from featcache.sample import write_sample

    cameras = {"observation.images.top": "video", "observation.images.wrist": "image" if image_camera else "video"}
    root = write_sample(out, layout, episodes=episodes, image_size=_grid(image_size), seed=seed, cameras=cameras)
    click.echo(f"wrote {root} ({layout})")


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option(
    "--rebuild", is_flag=True,
    help="Recompute the store (needed when old episodes or the spec's teacher or layout changed): built beside it, "
    "swapped in once verified.",
)  # fmt: skip
@click.option("--summary", "summary_path", type=click.Path(dir_okay=False), help="Also write the JSON result here.")
@reported()
def run(spec: str, rebuild: bool, summary_path: str | None) -> None:
    """Bring a store up to date with its dataset: extract → verify → publish, under the store's lock.

    For cron, systemd and SLURM. Exit codes: 0 updated or nothing to do (see "status"), 2 bad input (including a
    spec whose teacher or layout is not the store's), 3 partial failure (nothing new published), 75 another process
    writes the store, 1 any other error.

    Example: featcache run pipelines/libero.toml --summary /var/log/featcache/libero.json
    """
    from featcache.jobs import EXIT_CODES, JobFailed, load_job_spec, run_job, status_of

    def report(result: dict) -> None:
        text = json.dumps(result, indent=2)
        click.echo(text)
        if summary_path:
            Path(summary_path).parent.mkdir(parents=True, exist_ok=True)
            Path(summary_path).write_text(text + "\n")

    try:
        report(run_job(load_job_spec(spec), rebuild=rebuild).to_dict())
    except JobFailed as err:
        report(err.result.to_dict())
        raise
    except FeatcacheError as err:
        status = status_of(err)
        report({"spec": spec, "status": status, "error": str(err), "exit_code": EXIT_CODES[status]})
        raise
