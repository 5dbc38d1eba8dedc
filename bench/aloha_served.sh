#!/usr/bin/env bash
# The ALOHA checkpoint served and evaluated on the suites' configurations, beside the open-loop replay of the same
# demos (docs/aloha/README.md). Run from the repository root:
#
#   bash bench/aloha_served.sh CKPT OUT SPLIT [serve flags...]
#
# SPLIT picks the layouts and the seed: `tuning` (layouts 100-103, seed 5: where levers are chosen) or `standing`
# (layouts 200-209, seed 11: nothing is chosen on them). CONFIGS (env) overrides the configurations (default: every
# held-out one of sim_clients/aloha_splits.json); POLICIES (env) which rows run (default: "model replay"); CONTROL
# (env) a --demo-task for every trial (a control: another configuration's demo); REPLAN (env) the client's replan
# interval (default 25 steps). Results: OUT/<policy>/results.json.
set -eu
cd "$(dirname "$0")/.."
CKPT=$1; OUT=$2; SPLIT=$3; shift 3
case $SPLIT in
  tuning) FIRST=100; TRIALS=${TRIALS:-4}; SEED=5 ;;
  standing) FIRST=200; TRIALS=${TRIALS:-10}; SEED=11; SEALED=--sealed ;;  # sim_clients/sealed_split.json
  *) echo "SPLIT: expected tuning or standing, got $SPLIT" >&2; exit 2 ;;
esac
UNSEEN="import json; s = json.load(open('sim_clients/aloha_splits.json'))['suites']
print(' '.join(c for v in s.values() for c in v['unseen']))"
CONFIGS=${CONFIGS:-$(.venv/bin/python -c "$UNSEEN")}
POLICIES=${POLICIES:-model replay}
COMMON=(--sim aloha --tasks $CONFIGS --trials "$TRIALS" --first-trial "$FIRST" --seed "$SEED" --replan "${REPLAN:-25}" --no-progress ${SEALED:-})
[ -n "${CONTROL:-}" ] && COMMON+=(--demo-task "$CONTROL")
export MUJOCO_GL=egl OMP_NUM_THREADS=1
mkdir -p "$OUT"
for policy in $POLICIES; do
  if [ "$policy" = model ]; then
    read -r SRV URL < <(.venv/bin/python -m contextflow.server.launch --log "$OUT/server.log" -- \
      --ckpt "$CKPT" --torch-threads 1 "$@") || exit 1
    .venv/bin/contextflow-eval --server "$URL" "${COMMON[@]}" --out "$OUT/model" || { kill "$SRV"; exit 1; }
    kill "$SRV"
  else
    .venv/bin/contextflow-eval --policy "$policy" "${COMMON[@]}" --out "$OUT/$policy"
  fi
done
