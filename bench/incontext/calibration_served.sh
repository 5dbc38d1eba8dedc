#!/usr/bin/env bash
# The bundled checkpoint served, the four held-out LIBERO tasks with the object moved 10 cm, init states 40-44, seed 13,
# with the exact calibration and with it declared off by 2 deg / 2 cm (contextflow-eval --calib-noise); results in
# docs/calibration/served_*. Run from the repository root: bash bench/incontext/calibration_served.sh
cd "$(dirname "$0")/../.."
read -r SRV URL < <(OMP_NUM_THREADS=1 .venv/bin/python -m contextflow.server.launch \
  --log "${TMPDIR:-/tmp}/served_calib_server.log" -- --torch-threads 1) || exit 1
for noise in "0 0" "2 2"; do
  tag=$(echo $noise | tr ' ' '_')
  for st in "libero_object 5 7" "libero_spatial 3 8"; do
    set -- $st
    extra=""; [ "$noise" != "0 0" ] && extra="--calib-noise $noise"
    OMP_NUM_THREADS=1 .venv/bin/contextflow-eval --server $URL --suite $1 --tasks $2 $3 --trials 5 --first-trial 40 --seed 13 --sealed --move-target 10 --fast-render $extra --out docs/calibration/served_${tag}_$1 --no-progress
  done
done
kill $SRV
