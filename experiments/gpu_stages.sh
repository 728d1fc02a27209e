#!/usr/bin/env bash
# One device call of staged-task rows (experiments/stages.py): one process per spec
# TASK:ROW[:SEEDS[:DATA[:FLAGS]]] on the one GPU (tiny fits are latency-bound, so several share it well: MPS and
# one compilation cache, experiments/gpu_share.sh), each in OUT/stages/p<i>, its row written when
# its fits and rollouts end; OUT/stages/stages_runs.jsonl gathers them. ROW is a row name of
# stages.py (spaces allowed, no colon); SEEDS comma-separated (default: the table's 0-4); DATA a
# demos folder other than data/demos (a fresh draw, e.g. data/demos/draws/s1: its rows name its
# checksums, so they count only for that draw's table, `make stages ARGS="--table-only --data DIR --out DIR"`);
# STAGES_ARGS: more flags of stages.py for every process (e.g. --episodes 32); a spec's fifth field,
# more for that process alone: "patrol:$BC_RNN:0:data/demos/draws/s1:--bc-rnn-pretune episode" trains
# that seed's whole-episode tuning group beside the process of the same spec without it, which
# reads it when its own groups are done (experiments/bc_rnn.py tune: about half a seed's wall time).
# A cell needs seeds 0-4, and rows of disjoint seeds of one cell combine, so a cell can be split
# over processes: the processes of one task share its compiled programs through the cache.
# Everything comes back as OUT/stages.tar.gz (rows, paths, logs: one returned file). Then, here:
#   tar xzf stages.tar.gz -C /tmp && cat /tmp/stages/stages_runs.jsonl >> results/stages_runs.jsonl
#   make stages ARGS=--table-only
# Every fit of the library's learners checkpoints under CKPT (default runs/stages_checkpoints, in
# the repository, so that a call can carry it; stages.py --checkpoints): a process the limit cuts
# loses its row but not its fit. Its checkpoints come back as OUT/stages_checkpoints.tar.gz; unpack
# it at the repository root, carry runs/stages_checkpoints in the next call with the same specs,
# and each fit goes on from its last checkpoint; the GRU reference's seeds too. BC-RNN checkpoints
# every chunk, but its state is large (47 MB per seed while it tunes, 23 MB while it fits, 8 MB once
# fitted: experiments/bc_rnn.py), more than a call can return or carry, so its checkpoints stay on
# the machine: a BC-RNN process resumes only in a call that finds the machine warm (within 30 s of
# the last). Give each process of the references one seed.
# Usage (on the GPU machine, wheels installed):
#   bash experiments/gpu_stages.sh OUT SECONDS "patrol:SPFFO (library defaults):0,1" "cue:BC-RNN (LSTM 2x400, GMM 5, reference):0" ...
set -u
out=${1:?out dir}; limit=${2:?seconds}; shift 2
[ $# -gt 0 ] || { echo "gpu_stages: no TASK:ROW[:SEEDS[:DATA[:FLAGS]]] given" >&2; exit 2; }
ckpt=${CKPT:-runs/stages_checkpoints}
mkdir -p "$out/stages/logs" "$ckpt"
# shellcheck source=experiments/gpu_share.sh
. "$(dirname "$0")/gpu_share.sh"
gpu_share_start
echo "gpu_stages: $# processes, $SPFFO_GPU_SHARING, ${limit} s"
start=$(date +%s)
i=0
for spec in "$@"; do
  IFS=: read -r task row seeds data flags <<< "$spec"
  # shellcheck disable=SC2086  # the seeds, flags and STAGES_ARGS are lists of words
  timeout "$limit" python3 experiments/stages.py --tasks "$task" --methods "$row" ${seeds:+--seeds ${seeds//,/ }} ${data:+--data $data} \
    --checkpoints "$ckpt" ${STAGES_ARGS:-} ${flags:-} --out "$out/stages/p$i" > "$out/stages/logs/$i-$task.log" 2>&1 &
  i=$((i + 1))
done
wait
gpu_share_stop
echo "wall $(( $(date +%s) - start )) s"
cat "$out"/stages/p*/stages_runs.jsonl > "$out/stages/stages_runs.jsonl" 2> /dev/null
for f in "$out"/stages/logs/*.log; do echo "== $f"; grep -E "success|rror" "$f" | tail -3 | cut -c1-300; done
tar czf "$out/stages.tar.gz" -C "$out" stages && rm -rf "$out/stages"
# What a next call resumes: each fit's latest checkpoint. Not its older one, its feature cache
# (remade from the demos) or its metrics.jsonl (a resumed fit's history then starts at the
# checkpoint, which no row reads): on patrol_long the metrics were 11-17 MB of a 5-seed fit's 21.
if [ -n "$(ls -A "$ckpt")" ]; then
  skip=(--exclude='features-*' --exclude=metrics.jsonl --exclude='BC_RNN_*')
  while IFS= read -r d; do
    for old in $(ls "$d" | grep -E '^[0-9]+$' | sort -n | head -n -1); do skip+=(--exclude="$d/$old"); done
  done < <(find "$ckpt" -type d -name checkpoints)
  tar czf "$out/stages_checkpoints.tar.gz" "${skip[@]}" "$ckpt"
fi
du -sh "$ckpt" "$out"/*.tar.gz
