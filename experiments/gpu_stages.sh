#!/usr/bin/env bash
# One device call's share of experiments/stages.py: one process per method, side by side on the
# one GPU (tiny fits are latency-bound, so several share it well), each on every TASK at the
# seeds 0-4, all appending to OUT/stages/stages_runs.jsonl. Each (task, method) is appended as
# it finishes, so a call cut by the timeout keeps every finished row: append the returned lines
# to results/stages_runs.jsonl and rebuild stages.md (`python experiments/stages.py --table-only`).
# Usage (on the GPU machine, wheels installed):
#   bash experiments/gpu_stages.sh OUT SECONDS "TASK ..." METHOD ...
# e.g. bash experiments/gpu_stages.sh $OUT 500 "patrol_signal patrol" SPFFO BC
set -u
out=${1:?out dir}; limit=${2:?seconds}; tasks=${3:?tasks}; shift 3
mkdir -p "$out/stages"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
start=$(date +%s)
i=0
for method in "$@"; do
  i=$((i + 1))
  # shellcheck disable=SC2086  # TASKS is a list
  timeout "$limit" python3 experiments/stages.py --tasks $tasks --methods "$method" --seeds 0 1 2 3 4 \
    --episodes 32 --out "$out/stages/m$i" > "$out/stages/m$i.log" 2>&1 &
done
wait
echo "wall $(( $(date +%s) - start )) s"
cat "$out"/stages/m*/stages_runs.jsonl > "$out/stages/stages_runs.jsonl" 2>/dev/null
for ((j = 1; j <= i; j++)); do grep -v -i warn "$out/stages/m$j.log" | tail -4 | cut -c1-200; done
