# The stages that tools/train_bundled.sh and tools/next_round.sh share (sourced, not run).
# The caller sets W (work dir), CV (the corevla CLI), WORKERS, TK_EPS and EVAL_EPS (and may set
# TK_QUERIES, `corevla data --takeover-queries`: N or LO-HI, default 30), and
# defines log(). Every stage is skipped when its output is complete, so reruns resume.
# SLOT0 (default named): `corevla train --keypoint-slot0` (docs/minivla.md; session 17:
# "handled", the labels of every run before it, asks one query for a pyramid's B and T).
SKILLS=pick,push,pull,place,stack

complete() { [ -f "$1/meta/info.json" ] && [ -f "$1/object_masks.npz" ]; }  # a finished recording

record_demos() {  # record_demos LABEL OUT EPS SEED_START [ARGS...]: clean expert demos, live masks
  local label=$1 out=$2 eps=$3 seed=$4; shift 4
  complete "$out" && return 0
  log "$label"
  $CV data langswitch --episodes-per-skill "$eps" --seed-start "$seed" --object-masks --workers "$WORKERS" \
    "$@" --out "$out"
}

record_takeover() {  # record_takeover R CKPT OUT: CKPT acts first, the expert takes over
  complete "$3" && return 0
  log "takeover round $1 from $2"
  $CV data langswitch --episodes-per-skill "$TK_EPS" --seed-start $((100000 + 100000 * $1)) --object-masks \
    --takeover-policy "$2" --takeover-queries "${TK_QUERIES:-30}" --workers "$WORKERS" --out "$3"
}

train_and_eval() {  # train_and_eval R STEPS INIT DATA...: $W/minivla_rR (warm from INIT if set), quick evals
  local r=$1 steps=$2 init=$3; shift 3
  local out="$W/minivla_r$r" from=()
  [ -n "$init" ] && from=(--init-from "$init")
  mkdir -p "$out"; [ -e "$out/cache" ] || ln -s ../cache "$out/cache"
  log "train round $r ($steps steps${init:+, from $init}) on $*"
  $CV train --data "$@" --out "$out" --steps "$steps" --ckpt-every 500 --threads "$WORKERS" \
    --warmup-steps "$([ -n "$init" ] && echo 100 || echo 500)" --object-masks auto --keypoint-slot0 "${SLOT0:-named}" "${from[@]}"
  local s ev
  for s in 2000 $((2000 + EVAL_EPS)); do  # keyed on the step count: training on gives a new eval
    ev="$W/eval_r${r}_n${steps}_$s"
    [ -f "$ev/summary.md" ] || $CV eval --policy "$out" --skills "$SKILLS" --episodes "$EVAL_EPS" \
      --seed-start "$s" --validity static --workers "$WORKERS" --out "$ev"
  done
}
