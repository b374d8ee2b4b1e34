"""RLDS read throughput: an RLDS folder's frames (JPEG in TFRecord, Pillow) against the LeRobot v3.0 path.

The same frames three ways, each decoded whole episode by episode through featcache's source, in one process pinned
to one core, rounds alternating:
* LeRobot v3.0, one video camera (AV1 as lerobot encodes by default, or H.264), PyAV;
* LeRobot v3.0, one PNG image camera (the layout of HuggingFaceVLA/libero);
* RLDS: the video's decoded frames written as TFDS writes them (JPEG quality 95, one Example per episode).
The RLDS frames are checked to be the JPEG round trip of the video's (mean absolute difference printed).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
from _common import BENCH_DIR, CAMERA, interleaved, machine_header, median, quiet_fd2, sample_dataset, table  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--size", type=int, default=256, help="frame side (LIBERO and Bridge RLDS: 256)")
    parser.add_argument("--codec", default="av1", help="the video camera's codec: av1 (lerobot's default) or h264")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core: what one worker process gets

    from featcache.sources import SourceSpec, open_source
    from featcache.sources.rlds import RLDSSource
    from tests.helpers import write_rlds_dataset

    machine_header("RLDS read throughput (TFRecord + JPEG, Pillow) vs LeRobot v3.0 (video, PNG), one core")
    lengths = [args.episode_length] * args.episodes
    size = (args.size, args.size)
    video_root = sample_dataset(f"rlds-video-{args.codec}-{args.size}", lengths, size,
                                vcodec=None if args.codec == "av1" else args.codec)
    png_root = sample_dataset(f"rlds-png-{args.size}", lengths, size, storage="image")
    video = open_source(SourceSpec(root=str(video_root)))
    decoded = {e.index: video.frames(CAMERA, e, 0, e.length) for e in video.info.episodes}
    rlds_root = BENCH_DIR / "data" / f"rlds-{args.codec}-{args.size}-{args.episodes}x{args.episode_length}" / "1.0.0"
    with quiet_fd2():
        write_rlds_dataset(rlds_root, [lengths[: len(lengths) // 2], lengths[len(lengths) // 2:]], cameras=("image",),
                           size=size, name="bench_rlds", frame_of=lambda episode, frame, camera: decoded[episode][frame])
    sources = {
        f"LeRobot v3.0, video ({args.codec})": (video, CAMERA),
        "LeRobot v3.0, PNG images": (open_source(SourceSpec(root=str(png_root))), CAMERA),
        "RLDS (JPEG q95 in TFRecord)": (RLDSSource(SourceSpec(root=str(rlds_root))), "image"),
    }
    rlds, _ = sources["RLDS (JPEG q95 in TFRecord)"]
    error = np.mean([np.abs(rlds.frames("image", e, 0, e.length).astype(np.int16) - decoded[e.index]).mean()
                     for e in rlds.info.episodes])  # fmt: skip

    def read_all(source, camera):  # with >= 3 episodes no RLDS record is still cached from the round before
        def run() -> None:
            for e in source.info.episodes:
                source.frames(camera, e, 0, e.length)

        return run

    runs = {name: read_all(source, camera) for name, (source, camera) in sources.items()}
    for run in runs.values():
        run()  # warm-up: page cache, codec libraries
    seconds = interleaved(runs, args.rounds)
    frames = sum(lengths)
    reference = median(seconds["RLDS (JPEG q95 in TFRecord)"])
    rows = []
    for name, times in seconds.items():
        megabytes = sum(p.stat().st_size for p in _files(sources[name][0])) / 1e6
        rows.append([name, frames / median(times), reference / median(times), f"{megabytes:.1f}",
                     ", ".join(f"{frames / t:.0f}" for t in times)])  # fmt: skip
    print(f"{args.episodes} episodes x {args.episode_length} frames of {args.size}x{args.size} RGB; one core; "
          f"median of {args.rounds} rounds, alternating; RLDS frames differ from the video's by {error:.2f} "
          "(mean absolute, 0-255: the JPEG round trip)\n")
    table(["path", "frames/s", "speed / RLDS's", "MB on disk", "frames/s per round"], rows)


def _files(source) -> list[Path]:
    root = Path(source.info.root)
    return [p for p in root.rglob("*") if p.is_file() and (p.suffix in (".mp4", ".parquet") or ".tfrecord-" in p.name)]


if __name__ == "__main__":
    started = time.perf_counter()
    main()
    print(f"\n(took {time.perf_counter() - started:.0f} s)")
