#!/usr/bin/env bash
# One device call's share of `make bench-recovery`: SHARDS processes of experiments/bench_recovery.py
# on the one GPU, all appending to OUT/recovery/recovery_runs.jsonl. It starts from the repository's
# results/recovery_runs.jsonl, so the next call goes on where this one stopped: copy the returned
# runs file (and recovery.md) over results/. The processes share what is left through claims
# (bench_recovery --deadline), longest expected first, and none starts what it is not expected to
# finish before SECONDS, so a call loses less to its own timeout.
#
# The fits are made of small kernels (a few per step), too small for one process to fill the GPU:
# hence several processes. Without help the driver time-slices the processes' contexts, one at a
# time; with the CUDA Multi-Process Service (started here as this user's daemon, with its own pipe directory, and quit
# at the end: no GPU setting changes) their kernels run side by side. MPS=0 skips it; where it does
# not start or a client cannot reach it, the call goes on time-sliced. Each row names which
# (`sharing`), since the estimates of later calls depend on it. The processes share one persistent
# compilation cache, so an instance of a cell that another process has compiled can skip its
# compiles (what that saves on the GPU was not measured).
# Only jax, flax, optax and numpy are needed: no wheels.
# Usage (on the GPU machine):
#   bash experiments/gpu_recovery.sh OUT SECONDS SHARDS [GRID [CONFIG]]
# (CONFIG: bench_recovery's --config, Config fields of a candidate default fit, as JSON;
# FAMILIES="a b" in the environment: only those families, so that two machines can share a grid)
# e.g. `PYTHONPATH=$PWD bash experiments/gpu_recovery.sh $OUT 560 5 full` in a 600-s device call: 5 of
# the largest cell, K=5 N=256 T=1000, about 330 s each on one H200 through MPS (8 processes together
# finished none in 550 s; with 14 the scheduler starts none of that cell and runs the smaller ones);
# OUT being the folder that comes back, a call cut short still returns every instance it finished.
set -u
out=${1:?out dir}; limit=${2:?seconds}; shards=${3:?shards}; grid=${4:-cpu}; config=${5:-"{}"}
mkdir -p "$out/recovery"
# shellcheck source=experiments/gpu_share.sh
. "$(dirname "$0")/gpu_share.sh"
[ -f results/recovery_runs.jsonl ] && cp results/recovery_runs.jsonl "$out/recovery/"
gpu_share_start
echo "gpu_recovery: $shards processes, $SPFFO_GPU_SHARING, ${limit} s"
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv -l 20 > "$out/recovery/gpu_use.csv" 2>&1 &
smi=$!
pids=()
for ((i = 0; i < shards; i++)); do
  timeout "$limit" python3 experiments/bench_recovery.py --out "$out/recovery" --grid "$grid" --config "$config" ${FAMILIES:+--families $FAMILIES} \
    --shard "$i/$shards" --deadline $((limit - 15)) --claims "$out/recovery/claims.$$" > "$out/recovery/shard$i.log" 2>&1 &
  pids+=($!)
done
wait "${pids[@]}"
kill "$smi" 2> /dev/null
gpu_share_stop
python3 experiments/bench_recovery.py --out "$out/recovery" --grid "$grid" --table-only
for ((i = 0; i < shards; i++)); do tail -n 3 "$out/recovery/shard$i.log"; done
