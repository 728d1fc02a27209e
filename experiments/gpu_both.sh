#!/usr/bin/env bash
# One device call that trains experts and runs sweeps side by side on the one GPU: it starts the
# MPS daemon once (experiments/gpu_share.sh), and gpu_experts.sh and gpu_sweep.sh join it.
# Usage (on the GPU machine, wheels installed):
#   bash experiments/gpu_both.sh OUT SECONDS "EXPERT SPECS" "SWEEP ARGS" SWEEP CHAINS ...
# e.g. bash experiments/gpu_both.sh $OUT 520 "ant:100000000:40" "--eval-episodes 64" halfcheetah:bc
# OUT/experts/experts.tar.gz and OUT/sweeps/runs.tar.gz come back, as from the two scripts.
set -u
out=${1:?out dir}; limit=${2:?seconds}; experts=${3?expert specs}; args=${4?sweep args}; shift 4
here=$(dirname "$0")
# shellcheck source=experiments/gpu_share.sh
. "$here/gpu_share.sh"
gpu_share_start
export SPFFO_GPU_SHARING CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY 2> /dev/null
pid=
if [ -n "$experts" ]; then
  # shellcheck disable=SC2086  # one spec per word
  bash "$here/gpu_experts.sh" "$out/experts" "$limit" $experts > "$out/experts.log" 2>&1 &
  pid=$!
fi
[ $# -gt 0 ] && bash "$here/gpu_sweep.sh" "$out/sweeps" "$limit" "$args" "$@"
[ -n "$pid" ] && wait "$pid"
cat "$out/experts.log" 2> /dev/null
gpu_share_stop
