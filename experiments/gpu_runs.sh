#!/usr/bin/env bash
# One device call: several `spffo_jax.pipeline.experiment` runs side by side on the one GPU, each a
# process of its own with its own --out (run directories under runs/). Each JOB is the
# experiment's arguments in one string. SPFFO runs checkpoint, so a run stopped by the timeout
# continues with --resume in the next call when runs/ is carried back. At the end runs/ (the
# latest checkpoint of each run included) and the logs are packed into OUT/runs.tar.gz.
# Usage (on the GPU machine, wheels installed): bash experiments/gpu_runs.sh OUT SECONDS JOB ...
# e.g. bash experiments/gpu_runs.sh $OUT 500 "--task biped --method bc --seeds 0 1 2 3 4 --out runs/biped/bc/a"
set -u
out=${1:?out dir}; limit=${2:?seconds}; shift 2
mkdir -p "$out/logs"
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
start=$(date +%s)
i=0
for job in "$@"; do
  i=$((i + 1))
  # shellcheck disable=SC2086  # JOB is a list of arguments
  timeout "$limit" python3 -m spffo_jax.pipeline.experiment --no-progress $job > "$out/logs/job$i.log" 2>&1 &
done
wait
echo "wall $(( $(date +%s) - start )) s"
i=0
for job in "$@"; do
  i=$((i + 1)); echo "== job$i: $job"; grep -v -i warn "$out/logs/job$i.log" | tail -3 | cut -c1-300
done
tar czf "$out/runs.tar.gz" runs "$out/logs" 2>/dev/null
ls -la "$out"
