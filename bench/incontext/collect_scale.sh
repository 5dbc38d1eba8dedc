#!/usr/bin/env bash
# Issue 23's data at scale, in rounds: each round adds EPISODES expert episodes per task, from fresh layouts that
# LIBERO samples from each scene's bddl regions (episode indices >= 1000: no evaluation (0-19), eval demo (45+) or
# offline episode (30+) uses them), with simulator labels (--labels), as one complete LeRobot dataset per suite and
# round, H.264 video. A round that finished is a dataset to train on and commit, whenever the run stops.
#
#   bench/incontext/collect_scale.sh                 # rounds 0.. into data/scale/rRR_SUITE, until killed
#   ROUNDS="3 4" EPISODES=2 bench/incontext/collect_scale.sh
#   bench/incontext/collect_scale.sh moved           # data/moved: objects moved (below), the 16 benchmark tasks
#
# `moved`: the task's object moved 0-15 cm and its destination 0-10 cm from where each layout puts them
# (contextflow-collect --move-target/--move-destination, a direction per episode), so a demo and a training frame of
# one task differ by more than LIBERO's 1-2 cm (episode indices >= 20000, seeds 100 + round).
#
# Seen tasks: the benchmark's 16 (LIBERO-Object and -Spatial minus the paper's four held-out ones) and 24
# LIBERO-90 tasks the expert solves whose scenes hold neither held-out object (tomato sauce, milk): docs/RESULTS.md
# session 6's 25 without task 50, whose prompt is task 46's (datasets key tasks by prompt; the collector refuses
# such a pair).
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=${BIN:-.venv/bin}
EPISODES=${EPISODES:-2}
ROUNDS=${ROUNDS:-$(seq 0 99)}
declare -A TASKS=([libero_object]="0 1 2 3 4 6 8 9" [libero_spatial]="0 1 2 4 5 6 7 9"
                  [libero_90]="46 47 48 51 53 55 56 57 58 60 61 62 67 72 85 74 77 87 9 14 19 27 36 69")
if [[ ${1:-} == moved ]]; then
  OUT=${OUT:-data/moved}; SUITES="libero_object libero_spatial"; START=20000; SEED0=100
  MOVE=(--move-target 0:15 --move-destination 0:10)
else
  OUT=${OUT:-data/scale}; SUITES="libero_object libero_spatial libero_90"; START=1000; SEED0=0; MOVE=()
fi
mkdir -p "$OUT/logs"
for r in $ROUNDS; do
  for suite in $SUITES; do
    dest=$(printf '%s/r%02d_%s' "$OUT" "$r" "$suite")
    [[ -f $dest/meta/info.json ]] && continue  # finished earlier
    rm -rf "$dest"
    # --fill retries up to 2x EPISODES indices per task: rounds are 100 indices apart, so they never overlap
    "$BIN/contextflow-collect" --suite "$suite" --tasks ${TASKS[$suite]} --episodes "$EPISODES" --fill \
      --start-index $((START + 100 * r)) --seed $((SEED0 + r)) --out "$dest" --image-size 64 --render-size 128 \
      --fast-render --video --labels "${MOVE[@]}" > "$OUT/logs/$(basename "$dest").log" 2>&1
    echo "$(date -u +%FT%TZ) done $dest: $(tail -1 "$OUT/logs/$(basename "$dest").log")"
  done
done
