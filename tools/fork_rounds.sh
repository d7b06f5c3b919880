#!/usr/bin/env bash
# The stack DAgger rounds of sessions 24-25 (issue 3), from a committed checkpoint on a machine
# that holds nothing but the repository. Round R records fork snippets from the previous
# round's rollouts (`corevla data --fork-every 3 --fork-length 32 --fork-sticky`, 40 stack
# rollouts at new seeds), trains warm from the previous round on the clean demos and every
# round's forks so far (DAgger aggregates), traces 8 stack episodes stage by stage
# (tools/diagnose_stack.py) and scores 50 stack episodes (issue 3's protocol, seeds from 2000).
# Each round's weights are copied to checkpoints/minivla_rR_fork so that they can be
# committed: the recorded data does not outlive the machine.
#   bash tools/fork_rounds.sh CKPT FIRST LAST [WORK_DIR]   (default WORK_DIR /root/corevla-data)
# e.g. `bash tools/fork_rounds.sh checkpoints/minivla_r10v_s20 14 16` rebuilds session 25's
# r14-r16. Round R's fork seeds start at 976000 + 1000 R (round 14: 990000), whatever FIRST
# is, and a round trains on the forks of every complete WORK_DIR/forks_rQ, Q < R, so that
# `... checkpoints/minivla_r14_fork 15 16` in the WORK_DIR that holds forks_r14 goes on with
# the same chain (elsewhere round 15 trains on its own forks only). Every stage resumes.
# Measured (session 25, Zen 4 2-vCPU VM): forks 24-26 min, features 5-10 min, 1,500 steps
# 28 min, diagnosis 3 min per round; on a slower VM (session 26, Zen 1) 5-8x that.
# FORK_EPS (40), STEPS_FIRST (1500: a chain's first round, no earlier forks), STEPS (1200),
# WORKERS (2), DIAG_SEEDS (2000-2007), STACK_EPS (50 stack episodes scored per round, in
# WORK_DIR/eval_rR_stackN; 0: none), DEMO_EPS (40: the clean demos per skill, seeds from
# 100000; stack's from 870000),
# KEEP_DIR (checkpoints: where minivla_rR_fork is copied), CV and PY (the corevla CLI and
# the Python that run each stage; the test swaps in a stub that only logs its arguments)
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 3 ] || { echo "usage: bash tools/fork_rounds.sh CKPT FIRST LAST [WORK_DIR]  (CKPT: round FIRST-1's checkpoint)" >&2; exit 2; }
CKPT=$1; FIRST=$2; LAST=$3; W=${4:-/root/corevla-data}
[ -f "$CKPT/model.safetensors" ] || { echo "no checkpoint at $CKPT (want a directory with model.safetensors)" >&2; exit 2; }
for n in "$FIRST" "$LAST"; do [[ "$n" =~ ^[1-9][0-9]*$ ]] || { echo "rounds must be numbers >= 1, got '$n'" >&2; exit 2; }; done
[ "$LAST" -ge "$FIRST" ] || { echo "LAST ($LAST) is before FIRST ($FIRST)" >&2; exit 2; }
FORK_EPS=${FORK_EPS:-40}; STEPS_FIRST=${STEPS_FIRST:-1500}; STEPS=${STEPS:-1200}; WORKERS=${WORKERS:-2}
DIAG_SEEDS=${DIAG_SEEDS:-2000-2007}; DEMO_EPS=${DEMO_EPS:-40}; STACK_EPS=${STACK_EPS:-50}
[[ "$STACK_EPS" =~ ^[0-9]+$ ]] || { echo "STACK_EPS must be a number >= 0, got '$STACK_EPS'" >&2; exit 2; }
CV=${CV:-.venv/bin/corevla}; PY=${PY:-.venv/bin/python}; KEEP_DIR=${KEEP_DIR:-checkpoints}
log() { echo "[fork_rounds $(date +%H:%M:%S)] $*"; }
source tools/round_lib.sh  # complete, record_demos (live object masks, skipped once complete)
mkdir -p "$W/cache"
demos="$W/demos${DEMO_EPS}x"; stack="$W/stack${DEMO_EPS}"
record_demos "clean demos: $demos" "$demos" "$DEMO_EPS" 100000 --skills pick,push,pull,place
record_demos "clean demos: $stack" "$stack" "$DEMO_EPS" 870000 --skills stack
prev=$CKPT; forks=()
for ((q = 1; q < FIRST; q++)); do  # earlier rounds' forks left in WORK_DIR (DAgger aggregates)
  if complete "$W/forks_r$q"; then forks+=("$W/forks_r$q"); log "aggregating $W/forks_r$q"; fi
done
for ((r = FIRST; r <= LAST; r++)); do
  f="$W/forks_r$r"; out="$W/minivla_r$r"
  record_demos "round $r: fork snippets from $prev" "$f" "$FORK_EPS" $((976000 + 1000 * r)) --skills stack \
    --takeover-policy "$prev" --takeover-queries 4-70 --fork-every 3 --fork-length 32 --fork-sticky
  forks+=("$f")
  steps=$([ "${#forks[@]}" -eq 1 ] && echo "$STEPS_FIRST" || echo "$STEPS")  # a chain's first round: no earlier forks
  mkdir -p "$out"; [ -e "$out/cache" ] || ln -s ../cache "$out/cache"
  if [ ! -f "$out/done_$steps" ]; then
    log "round $r: train $steps steps warm from $prev"
    $CV train --data "$demos" "$stack" "${forks[@]}" --out "$out" --steps "$steps" --ckpt-every 300 \
      --threads "$WORKERS" --warmup-steps 100 --object-masks auto --keypoint-slot0 named --init-from "$prev" \
      --snippet-skip 4
    touch "$out/done_$steps"
  fi
  keep="$KEEP_DIR/minivla_r${r}_fork"; mkdir -p "$keep"
  cp "$out/model.safetensors" "$out/train_config.json" "$keep/"
  [ -f "$W/diag_r$r.jsonl" ] || { log "round $r: stack stages at seeds $DIAG_SEEDS"
    $PY tools/diagnose_stack.py --policy "$out" --seeds "$DIAG_SEEDS" --out "$W/diag_r$r.jsonl"; }
  ev="$W/eval_r${r}_stack$STACK_EPS"
  [ "$STACK_EPS" -eq 0 ] || [ -f "$ev/summary.md" ] || { log "round $r: $STACK_EPS stack episodes from seed 2000"
    $CV eval --policy "$out" --skills stack --episodes "$STACK_EPS" --seed-start 2000 --validity static \
      --workers "$WORKERS" --out "$ev"; }
  prev=$out
done
log "done: ${keep} (commit it); stages in $W/diag_r*.jsonl, stack success in $W/eval_r*_stack*/summary.md"
