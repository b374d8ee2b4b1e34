"""Starting a scheduled run: how long `featcache run` takes when there is nothing to do, and what pinning a VGGT-1B
sized checkpoint costs the first time and every later time.

Measured in one run, as separate processes (each pays its own imports, as cron's would):
* a no-op ``featcache run`` (the store up to date and verified) with a local checkpoint (the reference's tiny one);
* a bad option (``featcache extract --batch-size 0``) and ``featcache run --help``;
* resolving ``--teacher-weights`` for a file of VGGT-1B's size and tensors (5.03 GB; sparse, so it costs no disk):
  the checkpoint checked from its safetensors header, then its sha256 computed (first run) or found in the memo of
  (path, size, mtime_ns, inode) (every later run).

Usage: python bench/start_time.py [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

from _common import BENCH_DIR, machine_header, median, sample_dataset, table

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO / "tests" / "reference"
FEATCACHE = str(Path(sys.executable).with_name("featcache"))


def sparse_vggt_1b(path: Path) -> int:
    """A float32 safetensors file with every tensor of the released VGGT-1B, its data a hole: returns its size."""
    rows = [line.split("\t") for line in (REFERENCE / "vggt_1b_state_dict.tsv").read_text().splitlines()[1:]]
    header, offset = {}, 0
    for key, shape, *_ in rows:
        dims = [int(n) for n in shape.split(",") if n]
        count = 1
        for n in dims:
            count *= n
        header[key] = {"dtype": "F32", "shape": dims, "data_offsets": [offset, offset + 4 * count]}
        offset += 4 * count
    encoded = json.dumps(header).encode()
    encoded += b" " * (-len(encoded) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(encoded)) + encoded)
        f.truncate(8 + len(encoded) + offset)
    return path.stat().st_size


def seconds(command: list[str], env: dict[str, str], cwd: Path, expect: int = 0) -> float:
    began = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    took = time.perf_counter() - began
    if done.returncode != expect:
        raise SystemExit(f"{' '.join(command)} exited {done.returncode}: {done.stderr[-2000:]}")
    return took


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    machine_header("Starting a scheduled run")

    work = BENCH_DIR / "start-time"
    work.mkdir(parents=True, exist_ok=True)
    env = os.environ | {"FEATCACHE_CACHE_DIR": str(work / "cache")}
    root = sample_dataset("start-time", [5, 4], image_size=(64, 64))
    spec = work / "job.toml"
    spec.write_text(
        f'[source]\nroot = "{root}"\n[teacher]\nconfig = "{REFERENCE / "vggt_tiny_ref_a.json"}"\n'
        f'weights = "{REFERENCE / "vggt_tiny_ref_a.weights.safetensors"}"\ngrid = [4, 4]\n'
        f'[store]\npath = "{work / "store.zarr"}"\n[cluster]\nworkers = 0\n[verify]\nlevel = "checksums"\n'
    )
    seconds([FEATCACHE, "run", str(spec)], env, work)  # makes the store: later runs have nothing to do
    noop = [seconds([FEATCACHE, "run", str(spec)], env, work) for _ in range(args.rounds)]
    bad = [seconds([FEATCACHE, "extract", "--out", "x.zarr", "--batch-size", "0", "--random-init"], env, work, 2)
           for _ in range(args.rounds)]  # fmt: skip
    helps = [seconds([FEATCACHE, "run", "--help"], env, work) for _ in range(args.rounds)]

    checkpoint = work / "vggt-1b-sized.safetensors"
    size = sparse_vggt_1b(checkpoint)
    resolve = [sys.executable, "-c", "import sys; from featcache.teachers.registry import resolve_teacher; "
               f"resolve_teacher('vggt-1b', weights={str(checkpoint)!r}); assert 'torch' not in sys.modules"]  # fmt: skip
    first = seconds(resolve, env, work)
    later = [seconds(resolve, env, work) for _ in range(args.rounds)]
    checkpoint.unlink()

    table(
        ["what (separate processes)", "seconds (median)", "runs"],
        [
            ["no-op `featcache run`, local checkpoint (tiny)", median(noop), len(noop)],
            ["bad option: `featcache extract --batch-size 0`", median(bad), len(bad)],
            ["`featcache run --help`", median(helps), len(helps)],
            [f"pin a VGGT-1B-sized checkpoint ({size / 1e9:.2f} GB), first time: header + sha256", first, 1],
            ["the same, later runs: header + remembered sha256", median(later), len(later)],
        ],
    )
    print(f"\nPinning a VGGT-1B-sized checkpoint again costs {median(later) / first:.3f}x its first time.")


if __name__ == "__main__":
    main()
