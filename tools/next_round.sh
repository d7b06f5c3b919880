#!/usr/bin/env bash
# One more DAgger-style round of the bundled minivla on a machine that holds nothing but
# the repository (issue 3): the recorded data of earlier rounds does not outlive a machine,
# only the committed checkpoints do. From checkpoint CKPT (round R-1) it records
#   1. takeover round R: TK_EPS episodes per skill where CKPT acts first and the scripted
#      expert takes over (seeds from 100000 + 100000 R, as tools/train_bundled.sh),
#   2. DEMO_EPS clean demonstrations per skill (seeds from 100000: a prefix of the
#      recipe's demos), so the round keeps rehearsing every skill from its first frame,
# then warm-starts from CKPT for STEPS steps on both and runs the quick eval (8 episodes
# per skill at seeds 2000 and 2008). Every stage resumes after an interruption.
# Measured on the 2-vCPU AMD EPYC VM (session 12, round 3): takeover round 36 min, 40 demos
# per skill 18 min, frozen features of both 30 min, 3000 steps 43 min, quick eval 6 min.
# Session 15 (round 4): takeover 43 min (an eval beside it), demos 20.5 min, features 24 min,
# 3000 steps 39 min, quick eval 4.5 min.
#   bash tools/next_round.sh CKPT R [WORK_DIR]      (default WORK_DIR /root/corevla-data)
# TK_EPS (60), TK_QUERIES (30, or LO-HI: the policy's queries before the takeover), DEMO_EPS (40), STEPS (3000), WORKERS (2), EVAL_EPS (8), SLOT0 (named, see round_lib.sh),
# EXTRA_DATA (space-separated finished datasets trained on as well, e.g. earlier rounds'
# takeover data still on this machine: DAgger aggregates every round's corrections)
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { echo "usage: bash tools/next_round.sh CKPT R [WORK_DIR]  (CKPT: the round R-1 checkpoint)" >&2; exit 2; }
CKPT=$1; R=$2; W=${3:-/root/corevla-data}
[ -f "$CKPT/model.safetensors" ] || [ -f "$CKPT" ] || { echo "no checkpoint at $CKPT (want a directory with model.safetensors)" >&2; exit 2; }
[[ "$R" =~ ^[1-9][0-9]*$ ]] || { echo "R must be a round number >= 1, got '$R'" >&2; exit 2; }
TK_EPS=${TK_EPS:-60}; DEMO_EPS=${DEMO_EPS:-40}; STEPS=${STEPS:-3000}; WORKERS=${WORKERS:-2}; EVAL_EPS=${EVAL_EPS:-8}
read -r -a EXTRA <<< "${EXTRA_DATA:-}"
CV=.venv/bin/corevla
log() { echo "[next_round $(date +%H:%M:%S)] $*"; }
source tools/round_lib.sh
for d in "${EXTRA[@]}"; do complete "$d" || { echo "EXTRA_DATA: $d is not a finished dataset (want meta/info.json and object_masks.npz)" >&2; exit 2; }; done
mkdir -p "$W/cache"
tk="$W/takeover_r$R"; demos="$W/demos$DEMO_EPS"
record_takeover "$R" "$CKPT" "$tk"
record_demos "clean demos ($DEMO_EPS per skill)" "$demos" "$DEMO_EPS" 100000
train_and_eval "$R" "$STEPS" "$CKPT" "$demos" "$tk" "${EXTRA[@]}"
log "done: $W/minivla_r$R (quick evals: $W/eval_r${R}_n${STEPS}_*/summary.md)"
