#!/usr/bin/env bash
# One device call: several experts at once, each in its own process on the one GPU, sharing it
# through MPS with one compilation cache (experiments/gpu_share.sh). Each run continues from
# data/experts/<task>.{json,msgpack,resume.msgpack} (PPO) or <task>.sac/ (SAC) when those exist
# (train_experts.py --resume), and writes its params, resume state and card after every
# evaluation, so a process stopped by its timeout keeps its last evaluation and the next call
# goes on from there. Everything is packed into OUT/experts.tar.gz (the device tool returns few
# files); unpack it over data/ (`tar xzf experts.tar.gz -C data`).
# Usage (on the GPU machine, wheels installed):
#   bash experiments/gpu_experts.sh OUT SECONDS task:steps[:evals[:trainer]] ...
# e.g. bash experiments/gpu_experts.sh $OUT 540 hopper:6553600:20:sac halfcheetah:50000000
set -u
out=${1:?out dir}; limit=${2:?seconds}; shift 2
mkdir -p "$out/experts" "$out/logs"
# shellcheck source=experiments/gpu_share.sh
. "$(dirname "$0")/gpu_share.sh"
export JAX_DEFAULT_MATMUL_PRECISION=highest
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
gpu_share_start
echo "gpu_experts: $# processes, $SPFFO_GPU_SHARING, ${limit} s"
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv -l 20 > "$out/logs/gpu_use.csv" 2>&1 &
smi=$!
pids=()
for spec in "$@"; do
  IFS=: read -r task steps evals trainer <<<"$spec"
  for f in data/experts/"$task".json data/experts/"$task".msgpack data/experts/"$task".resume.msgpack \
      data/experts/"$task".sac; do
    [ -e "$f" ] && cp -r "$f" "$out/experts/"
  done
  timeout "$limit" python3 experiments/train_experts.py --task "$task" --out "$out/experts" --resume \
    --timesteps "$steps" ${evals:+--num-evals "$evals"} ${trainer:+--trainer "$trainer"} > "$out/logs/$task.log" 2>&1 &
  pids+=($!)
done
wait "${pids[@]}"
kill "$smi" 2> /dev/null
gpu_share_stop
for f in "$out"/logs/*.log; do echo "== $f"; grep -v -i "warn" "$f" | tail -2 | cut -c1-300; done
tar czf "$out/experts.tar.gz" -C "$out" experts logs && rm -rf "$out/experts" "$out/logs"
