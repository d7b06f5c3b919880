#!/usr/bin/env bash
# Every figure that needs the bundled policy (issues 3, 5, 6, 7, 8), in dependency order,
# once a checkpoint is shipped in src/corevla/policy/minivla/weights/. Each step resumes
# (rerun the script after an interruption). ~10-14 h on this 2-core machine; the
# reduced protocol (REDUCED=1) runs 10 instead of 20 episodes per switch cell.
# POLICY=CKPT BANK=FILE run it on a checkpoint that is not (yet) the bundled one.
#   bash tools/measure_bundled.sh [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
R=${1:-runs/bundled}
W=${WORKERS:-2}
EP=$([ "${REDUCED:-0}" = 1 ] && echo 10 || echo 20)
P=${POLICY:-minivla}
BANK=${BANK:-src/corevla/policy/minivla/weights/bank.npz}
CV=.venv/bin/corevla
PY=.venv/bin/python
M=bare,core,episode-reset,anchor-rollback,core-no-subset  # one manifest for every method
mkdir -p "$R"
# 1. detection bank from successful rollouts, seeds 0-500, 70/30 fit/calibration (issue 5)
[ -f "$BANK" ] || $CV calibrate --policy "$P" --episodes-per-task 50 --workers "$W" --out "$BANK"
# 2. No-Switch, 50 episodes per skill at unseen seeds, latents for the false-trigger count (issues 3, 5)
$CV eval --policy "$P" --skills pick,push,pull,place,stack --episodes 50 --seed-start 1000 \
  --validity static --record-latents 8 --workers "$W" --out "$R/noswitch"
$CV mincomp --policy "$P" --from-run "$R/noswitch" > "$R/mincomp.txt"
# 3. the nine switch pairs x three timings, bare first (issues 3, 7), then CoRe on the same manifest
$CV eval --policy "$P" --pairs all --timings all --episodes "$EP" --method "$M" --bank "$BANK" \
  --record-latents 8 --only-method bare --workers "$W" --out "$R/pairs"
$CV eval --policy "$P" --pairs all --timings all --episodes "$EP" --method "$M" --bank "$BANK" \
  --only-method core --save-frames --workers "$W" --out "$R/pairs"
# 4. detection: false triggers, trigger rate, delay, AUROC, both thresholds, score plots (issue 5)
$PY benchmarks/bench_detection.py --bank "$BANK" --runs "$R/noswitch" "$R/pairs" --out "$R/detection"
# 5. rollout fidelity from identical anchors: synth vs GT vs GT floor (issue 6)
$PY benchmarks/bench_rollout_fidelity.py --policy "$P" --out "$R/rollout_fidelity" --anchors 54
# 6. mechanism ablation on the same manifest (issue 7)
$CV eval --policy "$P" --pairs all --timings all --episodes "$EP" --method "$M" --bank "$BANK" \
  --only-method episode-reset,anchor-rollback,core-no-subset --workers "$W" --out "$R/pairs"
# 7. tables, figures and the HTML page (issue 8), screenshotted in headless Chromium
$CV report "$R/pairs" "$R/noswitch" --out "$R/report"
$PY tests/bench/chromium_cdp.py "$R/report/index.html" "$R/report/screenshot.png"
echo "done: $R (report: $R/report/index.html)"
