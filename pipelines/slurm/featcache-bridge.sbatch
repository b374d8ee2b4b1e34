#!/bin/bash
# BridgeData V2 → VGGT-1B features on a SLURM GPU allocation: a dask scheduler on the first node, one dask
# worker per GPU on every node, then `featcache run` as the client. Submit: sbatch pipelines/slurm/featcache-bridge.sbatch
# A preempted or failed job resumes from its finished shards when submitted again (`--requeue` does that by itself).
#SBATCH --job-name=featcache-bridge
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --mem-per-gpu=48G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=%x-%j.log
set -euo pipefail

: "${FEATCACHE_HOME:=/opt/glad-featcache}"
: "${FEATCACHE_DATA:=/data/featcache}"
: "${VGGT_WEIGHTS:=$FEATCACHE_DATA/weights/VGGT-1B/model.safetensors}"
export FEATCACHE_DATA VGGT_WEIGHTS
VENV="$FEATCACHE_HOME/.venv"
SCHEDULER_FILE="$FEATCACHE_DATA/dask/scheduler-$SLURM_JOB_ID.json"
mkdir -p "$(dirname "$SCHEDULER_FILE")" "$FEATCACHE_DATA/logs"

# The scheduler: one process, on this (the first) node.
"$VENV/bin/dask" scheduler --scheduler-file "$SCHEDULER_FILE" --no-dashboard &
SCHEDULER_PID=$!
trap 'kill $SCHEDULER_PID 2>/dev/null || true; rm -f "$SCHEDULER_FILE"' EXIT
for _ in $(seq 60); do [ -s "$SCHEDULER_FILE" ] && break; sleep 2; done
export DASK_SCHEDULER=$("$VENV/bin/python" -c "import json,sys; print(json.load(open(sys.argv[1]))['address'])" "$SCHEDULER_FILE")

# The workers: one per task, each task owns one GPU; three task threads ([cluster] threads_per_worker's default):
# while one shard runs the teacher on the GPU, the others decode and write.
srun --kill-on-bad-exit=0 "$VENV/bin/dask" worker --scheduler-file "$SCHEDULER_FILE" \
  --nworkers 1 --nthreads 3 --memory-limit 0 --no-dashboard &
WORKERS_PID=$!

# Wait for the workers, then run the job as the client. Its exit code is the job's: 0 updated or nothing to do,
# 2 bad input, 3 partial failure, 75 another run holds the store's lock.
"$VENV/bin/python" - "$SCHEDULER_FILE" "$SLURM_NTASKS" <<'PY'
import sys
from distributed import Client
Client(scheduler_file=sys.argv[1]).wait_for_workers(int(sys.argv[2]), timeout=600)
PY
set +e
"$VENV/bin/featcache" --log-format json run "$FEATCACHE_HOME/pipelines/bridge.toml" \
  --summary "$FEATCACHE_DATA/logs/bridge-$SLURM_JOB_ID.json"
STATUS=$?
kill $WORKERS_PID 2>/dev/null || true
exit $STATUS
