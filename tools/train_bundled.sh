#!/usr/bin/env bash
# The bundled minivla's recipe from a bare machine (issue 3): clean demonstrations with
# live object masks, a first training run from scratch, then DAgger-style takeover rounds,
# each followed by a warm-started run on everything recorded so far and a quick
# closed-loop No-Switch eval. Every stage resumes (rerun after an interruption; a stage
# whose output is complete is skipped), and all seeds are fixed, so the same command
# rebuilds the same data. Measured on the 2-vCPU AMD EPYC VM (session 8): demos 55 min,
# their frozen features ~40 min, training 1.1-1.4 steps/s (8000 steps ~1.8 h).
#   bash tools/train_bundled.sh [WORK_DIR]          (default /root/corevla-data/recipe)
# INIT=CKPT   start round 0 from a checkpoint (warm start) instead of from scratch
# ROUNDS=N    takeover rounds after round 0 (default 3)
# STEPS0, STEPS  training steps of round 0 / of each later round (default 8000 / 2500)
# FROM_ROUND=R  skip to round R (its policy, CKPT of round R-1, must exist)
# EPS, STACK_EPS, TK_EPS, EVAL_EPS  episodes per skill of the demos (100), the extra stack
#   demos (100), each takeover round (60) and each quick-eval seed set (8)
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-/root/corevla-data/recipe}
ROUNDS=${ROUNDS:-3}
STEPS0=${STEPS0:-8000}
STEPS=${STEPS:-2500}
FROM_ROUND=${FROM_ROUND:-0}
WORKERS=${WORKERS:-2}
EPS=${EPS:-100}; STACK_EPS=${STACK_EPS:-100}; TK_EPS=${TK_EPS:-60}; EVAL_EPS=${EVAL_EPS:-8}
CV=.venv/bin/corevla
log() { echo "[recipe $(date +%H:%M:%S)] $*"; }
source tools/round_lib.sh
mkdir -p "$W/cache"

# Clean demonstrations: EPS per skill (seeds from 100000) plus STACK_EPS more stack episodes
# (seeds from 900000; stack is the longest skill and the one policies solve least).
data_dirs=("$W/demos" "$W/demos_stack")
record_demos demos "$W/demos" "$EPS" 100000
record_demos "stack demos" "$W/demos_stack" "$STACK_EPS" 900000 --skills stack

for r in $(seq 0 "$ROUNDS"); do
  if [ "$r" -gt 0 ]; then
    tk="$W/takeover_r$r"
    data_dirs+=("$tk")
    [ "$r" -lt "$FROM_ROUND" ] && continue
    record_takeover "$r" "$W/minivla_r$((r - 1))" "$tk"
    train_and_eval "$r" "$STEPS" "$W/minivla_r$((r - 1))" "${data_dirs[@]}"
  else
    [ "$FROM_ROUND" -gt 0 ] && continue
    train_and_eval 0 "$STEPS0" "${INIT:-}" "${data_dirs[@]}"
  fi
done
log "done: $W (quick evals: $W/eval_r*/)"
