# Sourced by the gpu_*.sh scripts: how several processes share the one GPU of a device call.
#
# Without help the driver time-slices the processes' contexts, one at a time; with the CUDA
# Multi-Process Service their kernels run side by side (measured on 2026-12-24: six PPO expert
# runs stepped about 3-4x as many env steps/s in all through MPS as time-sliced). The daemon is
# started as this user, with its own pipe directory, and quit by gpu_share_stop: no GPU setting
# changes. MPS=0 skips it; where it does not start or a client cannot reach it, the call goes on
# time-sliced. SPFFO_GPU_SHARING says which, for the rows and cards that record it.
#
# The processes also share one persistent compilation cache (JAX_COMPILATION_CACHE_DIR, by
# default .jax_cache/ in the repository, which stays on a warm machine between calls), so a
# process whose program another has compiled, now or in an earlier call, skips the compile.
tmp=${TMPDIR:-/tmp}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache} \
  JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=-1
# A caller that started the daemon itself (one call running gpu_experts.sh and gpu_sweep.sh side
# by side) exports SPFFO_GPU_SHARING=mps and its pipe directory: the scripts then join it.
export SPFFO_GPU_SHARING=${SPFFO_GPU_SHARING:-time-sliced}

gpu_share_start() {
  [ "$SPFFO_GPU_SHARING" = mps ] && [ -n "${CUDA_MPS_PIPE_DIRECTORY:-}" ] && return 0
  [ "${MPS:-1}" = 1 ] && command -v nvidia-cuda-mps-control > /dev/null || return 0
  export CUDA_MPS_PIPE_DIRECTORY=$tmp/spffo-mps/pipe CUDA_MPS_LOG_DIRECTORY=$tmp/spffo-mps/log
  mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
  if nvidia-cuda-mps-control -d && timeout 120 python3 -c \
      "import jax, jax.numpy as jnp; assert jax.devices()[0].platform == 'gpu'; print(jnp.ones(3).sum())" > /dev/null; then
    SPFFO_GPU_SHARING=mps SPFFO_MPS_OWNER=$$
  else
    echo quit | nvidia-cuda-mps-control 2> /dev/null
    unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
  fi
}

gpu_share_stop() {
  [ "$SPFFO_GPU_SHARING" = mps ] && [ "${SPFFO_MPS_OWNER:-}" = $$ ] && echo quit | nvidia-cuda-mps-control
  return 0
}

# The device tool returns at most 8 files of 16 MiB each. The rows (each run's summary.json,
# config.json and eval.jsonl), the given cards and the logs go in OUT/rows.tar.gz, small whatever
# the runs wrote; the figures and models follow in OUT/runs.tar.gz only while it stays under
# 15 MiB (on 2026-12-24 five runs' directories packed to 26 MB and nothing came back).
gpu_pack_runs() {
  local out=$1; shift
  find runs \( -name summary.json -o -name config.json -o -name eval.jsonl \) -print0 2> /dev/null |
    tar czf "$out/rows.tar.gz" --null -T - "$@" "$out/logs" 2> /dev/null
  tar czf "$out/runs.tar.gz" --exclude=checkpoints --exclude=metrics.jsonl --exclude=tensorboard \
    --exclude='*.npz' runs 2> /dev/null
  if [ "$(stat -c %s "$out/runs.tar.gz")" -gt $((15 << 20)) ]; then
    echo "runs.tar.gz: $(du -h "$out/runs.tar.gz" | cut -f1), over 15 MiB: left out (rows.tar.gz has the rows)"
    rm "$out/runs.tar.gz"
  fi
  # Runs the call's limit cut (no summary.json): each in OUT/resume-<task>-<method>-<run>.tar.gz
  # with its files and its latest complete checkpoint alone (orbax keeps two), so that a later
  # call on another machine continues it (carry the unpacked run directory). On 2026-12-24 three
  # cut SPFFO runs on ant, both checkpoints each, packed to 55 MB in one file and did not come back.
  local d step name
  find runs -name config.json -printf '%h\n' 2> /dev/null | while read -r d; do
    [ -f "$d/summary.json" ] && continue
    step=$(find "$d/checkpoints" -mindepth 1 -maxdepth 1 -type d -regex '.*/[0-9]+' -printf '%f\n' 2> /dev/null |
      sort -n | tail -1)
    name=resume-$(echo "${d#runs/}" | tr '/' '-').tar.gz
    # shellcheck disable=SC2046  # one file per line, no spaces in run paths
    tar czf "$out/$name" $(find "$d" -maxdepth 1 -type f) ${step:+"$d/checkpoints/$step"} 2> /dev/null
    if [ "$(stat -c %s "$out/$name")" -gt $((15 << 20)) ]; then
      echo "$name: $(du -h "$out/$name" | cut -f1), over 15 MiB: left out"
      rm "$out/$name"
    fi
  done
  # The logs are in rows.tar.gz: as files of their own they would count against the 8 that return.
  rm -rf "$out/logs"
}
