#!/usr/bin/env bash
# One device call: `make sweep` chains in parallel processes on the one GPU (through MPS, one
# compilation cache: experiments/gpu_share.sh), each chain a list of methods run one after another
# (finished runs are skipped, so a second call continues). A task whose demos this machine lacks
# (the datasets drawn from the PPO/SAC experts are not shipped) gets them first from its expert,
# `spffo demos --missing`, once per task however many chains need it. At the end the run
# directories, without checkpoints, and the tasks' dataset cards (their checksums name the demos
# the runs read) are packed into OUT/rows.tar.gz, figures and models into OUT/runs.tar.gz while it
# stays small (gpu_pack_runs); unpack them at the repository root and run `make table`.
# Usage (on the GPU machine, wheels installed):
#   bash experiments/gpu_sweep.sh OUT SECONDS "ARGS" task:methods[:K] ...
# e.g. bash experiments/gpu_sweep.sh $OUT 480 "--eval-episodes 64" ant:spffo,bc biped:spffo:8
set -u
out=${1:?out dir}; limit=${2:?seconds}; args=${3?extra experiment args}; shift 3
mkdir -p "$out/logs"
# shellcheck source=experiments/gpu_share.sh
. "$(dirname "$0")/gpu_share.sh"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
gpu_share_start
echo "gpu_sweep: $# chains, $SPFFO_GPU_SHARING, ${limit} s"
start=$(date +%s)
tasks=()
for spec in "$@"; do
  IFS=: read -r task methods k <<< "$spec"
  tasks+=("$task")
  log="$out/logs/${task}_${methods//,/-}_k${k:-4}.log"
  timeout "$limit" bash -c "flock data/demos/.$task.lock python3 -m spffo_jax.cli demos --tasks $task --missing \
      --no-progress >> '$out/logs/demos_$task.log' 2>&1 && make sweep PY=python3 RUNS=runs TASK=$task \
      SEEDS=${SEEDS:-5} METHODS=$methods OPTIONS=${k:-4} ARGS='--no-progress $args'" > "$log" 2>&1 &
done
wait
gpu_share_stop
echo "wall $(( $(date +%s) - start )) s"
for f in "$out"/logs/*.log; do echo "== $f"; grep -E "return|error|Error" "$f" | tail -8 | cut -c1-300; done
cards=$(printf 'data/demos/%s.json\n' $(printf '%s\n' "${tasks[@]}" | sort -u))
# shellcheck disable=SC2086  # one card path per line
gpu_pack_runs "$out" $cards
ls -la "$out"
