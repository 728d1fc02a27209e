#!/usr/bin/env bash
# One device call's share of `make bench-recovery`: SHARDS processes of experiments/bench_recovery.py
# on the one GPU (tiny fits are latency-bound, so several share it well; their compiles use the
# host's cores), all appending to OUT/recovery/recovery_runs.jsonl. It starts from the repository's
# results/recovery_runs.jsonl, so the next call goes on where this one stopped: copy the returned
# runs file (and recovery.md) over results/. The processes share what is left through claims
# (bench_recovery --deadline), longest expected first, and none starts what it is not expected to
# finish before SECONDS, so a call loses less to its own timeout. Instances expected to outlast
# a call with SHARDS processes (K=5 N=256 T=1000 with 14) wait for a call with fewer.
# Usage (on the GPU machine, wheels installed):
#   bash experiments/gpu_recovery.sh OUT SECONDS SHARDS [GRID]
# e.g. `bash experiments/gpu_recovery.sh $OUT 510 14 full` in a 600-s device call: OUT being the
# folder that comes back, a call cut short still returns every instance it finished.
set -u
out=${1:?out dir}; limit=${2:?seconds}; shards=${3:?shards}; grid=${4:-cpu}
mkdir -p "$out/recovery"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
[ -f results/recovery_runs.jsonl ] && cp results/recovery_runs.jsonl "$out/recovery/"
for ((i = 0; i < shards; i++)); do
  timeout "$limit" python3 experiments/bench_recovery.py --out "$out/recovery" --grid "$grid" \
    --shard "$i/$shards" --deadline $((limit - 15)) --claims "$out/recovery/claims.$$" > "$out/recovery/shard$i.log" 2>&1 &
done
wait
python3 experiments/bench_recovery.py --out "$out/recovery" --grid "$grid" --table-only
for ((i = 0; i < shards; i++)); do tail -n 3 "$out/recovery/shard$i.log"; done
