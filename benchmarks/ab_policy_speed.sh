#!/usr/bin/env bash
# bench_policy.py on two source trees, interleaved (old, new, old, new, ...) so that
# both see the same machine drift; for a code change's speed effect (issue 3).
#   bash benchmarks/ab_policy_speed.sh OLD_SRC NEW_SRC [CKPT] [RUNS]
# e.g. git worktree add /tmp/old <commit>; bash benchmarks/ab_policy_speed.sh /tmp/old/src src
set -euo pipefail
cd "$(dirname "$0")/.."
OLD=${1:?old src folder}; NEW=${2:?new src folder}; CKPT=${3:-checkpoints/minivla_r1_s9}; RUNS=${4:-3}
for i in $(seq 1 "$RUNS"); do
  for v in old new; do
    src=$NEW; [ "$v" = old ] && src=$OLD
    echo "== $v ($src) run $i"
    PYTHONPATH=$(realpath "$src") .venv/bin/python benchmarks/bench_policy.py --ckpt "$CKPT" --repeats 30 | tail -3
  done
done
