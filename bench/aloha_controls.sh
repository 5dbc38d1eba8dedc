#!/usr/bin/env bash
# The ALOHA table's controls (issue 44 part 5): does the served policy read the demo? On each held-out pick-and-place
# configuration (sim_clients/aloha_splits.json), every trial gets the expert's demo of
#   other_hand:   the same object placed with the other hand (the basket on the other side): which hand it uses;
#   other_object: another object (the red cube) with the same hand: it should not pick up the asked-for one;
# and text_only: the text-only model (recipe aloha_text) with no demo. Run from the repository root:
#
#   bash bench/aloha_controls.sh CKPT TEXT_CKPT OUT SPLIT
#
# SPLIT as bench/aloha_served.sh's (TRIALS per configuration, env: default 4). TEXT_CKPT: a checkpoint folder,
# `recipe:NAME` (built first by `recipes/run.py NAME`, e.g. recipe:aloha_text; a run already done is not redone), or
# `none` (no text_only row).
# Results: OUT/<control>/<config>/.
set -eu
cd "$(dirname "$0")/.."
CKPT=$1; TEXT=$2; OUT=$3; SPLIT=$4
if [ "${TEXT#recipe:}" != "$TEXT" ]; then
  .venv/bin/python recipes/run.py "${TEXT#recipe:}"
  TEXT=runs/recipes/${TEXT#recipe:}
fi
export TRIALS=${TRIALS:-4}
UNSEEN="import json; print(' '.join(json.load(open('sim_clients/aloha_splits.json'))['suites']['pick_place']['unseen']))"
for config in $(.venv/bin/python -c "$UNSEEN"); do
  item=$(echo "$config" | cut -d/ -f2); hand=$(echo "$config" | cut -d/ -f3)
  other=$([ "$hand" = left ] && echo right || echo left)
  tag=$(echo "$config" | tr / _)
  CONFIGS=$config CONTROL=pick_place/$item/$other POLICIES=model \
    bash bench/aloha_served.sh "$CKPT" "$OUT/other_hand/$tag" "$SPLIT"
  CONFIGS=$config CONTROL=pick_place/red_cube/$hand POLICIES=model \
    bash bench/aloha_served.sh "$CKPT" "$OUT/other_object/$tag" "$SPLIT"
done
[ "$TEXT" = none ] || POLICIES=model bash bench/aloha_served.sh "$TEXT" "$OUT/text_only" "$SPLIT" --retarget off
