#!/usr/bin/env bash
# One device call: several PPO experts at once, each in its own process on the one GPU (their
# compiles overlap on the host's cores; their kernels share the GPU). Each run continues from
# data/experts/<task>.{json,msgpack,resume.msgpack} when those exist (train_experts.py --resume),
# and writes its params, resume file and card after every evaluation, so a process stopped by
# its timeout keeps its last evaluation and the next call goes on from there. Everything is
# packed into OUT/experts.tar.gz (the device tool returns few files); unpack it over data/.
# Usage (on the GPU machine, wheels installed):
#   bash experiments/gpu_experts.sh OUT SECONDS task:steps[:evals] ...
set -u
out=${1:?out dir}; limit=${2:?seconds}; shift 2
mkdir -p "$out/experts" "$out/logs"
export XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
for spec in "$@"; do
  IFS=: read -r task steps evals <<<"$spec"
  for f in data/experts/"$task".json data/experts/"$task".msgpack data/experts/"$task".resume.msgpack; do
    [ -f "$f" ] && cp "$f" "$out/experts/"
  done
  timeout "$limit" python3 experiments/train_experts.py --task "$task" --out "$out/experts" --resume \
    --timesteps "$steps" ${evals:+--num-evals "$evals"} > "$out/logs/$task.log" 2>&1 &
done
wait
for f in "$out"/logs/*.log; do echo "== $f"; grep -v -i "warn" "$f" | tail -2 | cut -c1-300; done
tar czf "$out/experts.tar.gz" -C "$out" experts logs && rm -rf "$out/experts" "$out/logs"
