#!/usr/bin/env bash
# One device call's share of experiments/stages.py: one process per method, side by side on the
# one GPU (tiny fits are latency-bound, so several share it well), each on every TASK at the
# seeds 0-4, all appending to OUT/stages/stages_runs.jsonl. Each (task, method) is appended as
# it finishes, so a call cut by the timeout keeps every finished row: append the returned lines
# to results/stages_runs.jsonl and rebuild stages.md (`python experiments/stages.py --table-only`).
# Usage (on the GPU machine, wheels installed; STAGES_ARGS: more flags of stages.py, e.g. cue's
# --option-window 150, and each call's processes write under OUT/stages/<TAG>m<i>):
#   [STAGES_ARGS=...] [TAG=...] bash experiments/gpu_stages.sh OUT SECONDS "TASK ..." METHOD ...
# e.g. bash experiments/gpu_stages.sh $OUT 500 "patrol_signal patrol" SPFFO BC
# Two calls side by side (patrol's pieces of 50 steps, cue's of 150) then share OUT:
#   bash experiments/gpu_stages.sh $OUT 500 patrol PFFO & TAG=cue STAGES_ARGS="--option-window 150" \
#     bash experiments/gpu_stages.sh $OUT 500 cue PFFO; wait
set -u
out=${1:?out dir}; limit=${2:?seconds}; tasks=${3:?tasks}; shift 3
extra=${STAGES_ARGS:-}; tag=${TAG:-}
mkdir -p "$out/stages"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
start=$(date +%s)
i=0
for method in "$@"; do
  i=$((i + 1))
  # shellcheck disable=SC2086  # TASKS and STAGES_ARGS are lists
  timeout "$limit" python3 experiments/stages.py --tasks $tasks --methods "$method" --seeds 0 1 2 3 4 \
    --episodes 32 $extra --out "$out/stages/${tag}m$i" > "$out/stages/${tag}m$i.log" 2>&1 &
done
wait
echo "wall $(( $(date +%s) - start )) s"
cat "$out"/stages/*m*/stages_runs.jsonl > "$out/stages/stages_runs.jsonl" 2>/dev/null
for ((j = 1; j <= i; j++)); do grep -v -i warn "$out/stages/${tag}m$j.log" | tail -4 | cut -c1-200; done
