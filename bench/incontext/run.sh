#!/usr/bin/env bash
# The in-context benchmark on real LIBERO scenes (docs/RESULTS.md): collect scripted demos of the seen tasks of
# LIBERO-Object and LIBERO-Spatial, train every variant on them with the `cpu` recipe and one budget, then evaluate
# the paper's four held-out tasks of these suites through contextflow-serve and the client, one demo each.
#
#   bench/incontext/run.sh                     # everything, into runs/incontext
#   STAGES="eval report" bench/incontext/run.sh   # some stages again (collect demos train eval variants offline report)
#   STAGES=bundle [BUNDLE=contextflow_long] bench/incontext/run.sh   # OUT's checkpoint -> the bundled default
#   STAGES=curve [CURVE_STEPS="step_001000 step_002000"] bench/incontext/run.sh   # success vs training samples
#   STAGES=ckpt CKPT=checkpoints/default OUT=runs/x TRIALS=10 SEEN_TRIALS=0 [DEMOS=folder] \
#       [EVAL_FLAGS="--first-trial 20 --sealed"] bench/incontext/run.sh   # one checkpoint: held-out (+ seen) into OUT/eval_ckpt
#   make checkpoint RECIPE=default [EVAL=1]   # a checkpoint of checkpoints/ rebuilt by its runs (recipes/checkpoints.toml)
#
# Knobs (environment): OUT, PRESET, IMAGE, RENDER, EPISODES (per seen task), STEPS (per variant), TRIALS (per held-out
# task), SEEN_TRIALS (per seen task, ContextFlow only), JOBS (variants trained / evaluated side by side, one torch
# thread each: 3 on 2 cores keeps both busy while one job's sim waits on its server), VARIANTS, SEED, TRAIN_FLAGS,
# DATA, EXTRA_DATA, EVAL_FLAGS, DEMOS_ONLY, CURVE_VARIANT, CURVE_STEPS, CURVE_TRIALS (see below).
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=${BIN:-.venv/bin}
OUT=${OUT:-runs/incontext}
EPISODES=${EPISODES:-12}
STEPS=${STEPS:-1000}
TRIALS=${TRIALS:-20}
SEEN_TRIALS=${SEEN_TRIALS:-8}
JOBS=${JOBS:-3}
SEED=${SEED:-7}
VARIANTS=${VARIANTS:-"contextflow paper_attention plain mlp_l1 text_only"}
STAGES=${STAGES:-"collect demos variants offline report"}
DEMOS=${DEMOS:-$OUT/demos}  # the eval demos, one folder per suite (the demos stage writes here)
DATA=${DATA:-$OUT/data}    # the training datasets (collect writes here); data/incontext holds a committed copy
EXTRA_DATA=${EXTRA_DATA:-}    # more training datasets beside DATA's two (e.g. a LIBERO-90 collection); space-separated
TRAIN_FLAGS=${TRAIN_FLAGS:-}  # more contextflow-train flags for every variant (e.g. --init checkpoints/default)
EVAL_FLAGS=${EVAL_FLAGS:-}    # more contextflow-eval flags for every evaluation (e.g. --prompt=  : no task string, the demo alone)
DEMOS_ONLY=${DEMOS_ONLY:-0}    # 1: the demos stage makes the eval demos alone, not offline.py's held-out episodes
CURVE_VARIANT=${CURVE_VARIANT:-contextflow}  # `curve`: every saved step of this variant's run ...
CURVE_STEPS=${CURVE_STEPS:-}                 # ... or these step folders (step_001000 ...)
CURVE_TRIALS=${CURVE_TRIALS:-$TRIALS}        # ... with this many trials per held-out and seen task
PRESET=${PRESET:-cpu}     # training recipe (and model preset): paper on a GPU box
IMAGE=${IMAGE:-64}        # the model's image side (cpu preset 64, paper 224)
RENDER=${RENDER:-128}     # LIBERO render side before resizing (the paper: 256)
IMG=(--image-size "$IMAGE" --render-size "$RENDER" --fast-render)  # collect and eval render alike
mkdir -p "$OUT/logs"

# LIBERO task indices: the paper holds out spatial 3, 8 and object 5, 7 (train/split.py `paper`, PAPER_UNSEEN)
declare -A SEEN=([libero_object]="0 1 2 3 4 6 8 9" [libero_spatial]="0 1 2 4 5 6 7 9")
declare -A UNSEEN=([libero_object]="5 7" [libero_spatial]="3 8")
declare -A SEEN_EVAL=([libero_object]="0 4" [libero_spatial]="0 5")  # a sample of the seen tasks
declare -A FLAGS=([contextflow]="" [paper_attention]="--attention paper" [plain]="--variant plain"
                  [mlp_l1]="--head l1" [text_only]="--variant text_only")

stamp() { echo "$(date -u +%FT%TZ) $*" | tee -a "$OUT/stages.log"; }
timed() {  # timed NAME CMD...: runs CMD, appends "NAME seconds" to times.tsv
  local name=$1 t0=$SECONDS; shift
  stamp "start $name"
  "$@"
  printf '%s\t%d\n' "$name" $((SECONDS - t0)) >> "$OUT/times.tsv"
  stamp "done $name ($((SECONDS - t0)) s)"
}
parallel() {  # parallel FUNC ARG...: FUNC ARG for each ARG, JOBS at a time; fails if any did (after all ended)
  local f=$1; shift
  local running=0 failed=0
  for arg in "$@"; do
    "$f" "$arg" & running=$((running + 1))
    if ((running >= JOBS)); then wait -n || failed=1; running=$((running - 1)); fi
  done
  while ((running > 0)); do wait -n || failed=1; running=$((running - 1)); done
  return $failed
}

collect_suite() {
  timed "collect_$1" "$BIN/contextflow-collect" --suite "$1" --tasks ${SEEN[$1]} --episodes "$EPISODES" --fill \
    --start-index 20 --out "$DATA/$1" --overwrite "${IMG[@]}" --seed 0 > "$OUT/logs/collect_$1.log" 2>&1
}
demos_suite() {  # one demo per evaluated task from an init state past the trials' (20..): shared by all variants;
  # and two more episodes of each held-out task for offline.py's action error
  timed "demos_$1" "$BIN/contextflow-collect" --suite "$1" --tasks ${UNSEEN[$1]} ${SEEN_EVAL[$1]} --episodes 1 \
    --fill --start-index 45 --npz "$DEMOS/$1" "${IMG[@]}" --seed 1 > "$OUT/logs/demos_$1.log" 2>&1
  [[ $DEMOS_ONLY == 1 ]] && return
  timed "heldout_$1" "$BIN/contextflow-collect" --suite "$1" --tasks ${UNSEEN[$1]} --episodes 2 --fill \
    --start-index 30 --npz "$OUT/heldout/$1" "${IMG[@]}" --seed 2 > "$OUT/logs/heldout_$1.log" 2>&1
}
train_variant() {
  timed "train_$1" "$BIN/contextflow-train" --data "$DATA/libero_object" "$DATA/libero_spatial" $EXTRA_DATA \
    --preset "$PRESET" --steps "$STEPS" --split paper --threads 1 --out "$OUT/ckpt/$1" ${FLAGS[$1]} $TRAIN_FLAGS \
    > "$OUT/logs/train_$1.log" 2>&1
}
eval_ckpt() {  # eval_ckpt CKPT EVAL_OUT TRIALS SEEN_TRIALS: a server on CKPT (port 0: it prints its address),
  # then the eval client on the held-out tasks (and SEEN_TRIALS per sampled seen task) against it
  local ckpt=$1 dest=$2 trials=$3 seen_trials=$4
  local name=${dest#"$OUT/"}; name=${name//\//_}
  local log="$OUT/logs/serve_$name.log" pid url
  read -r pid url < <("$BIN/python" -m contextflow.server.launch --log "$log" --timeout 300 -- --ckpt "$ckpt" \
    --torch-threads 1) || { echo "server for $ckpt did not start: $log" >&2; return 1; }
  for suite in libero_object libero_spatial; do
    timed "${name}_$suite" "$BIN/contextflow-eval" --server "$url" --suite "$suite" --tasks ${UNSEEN[$suite]} \
      --trials "$trials" --seed "$SEED" --demo-from "$DEMOS/$suite" --out "$dest/unseen_$suite" \
      --render-size "$RENDER" --fast-render --no-progress $EVAL_FLAGS > "$OUT/logs/${name}_$suite.log" 2>&1
    if [[ $seen_trials -gt 0 ]]; then
      timed "${name}_seen_$suite" "$BIN/contextflow-eval" --server "$url" --suite "$suite" \
        --tasks ${SEEN_EVAL[$suite]} --trials "$seen_trials" --seed "$SEED" --demo-from "$DEMOS/$suite" \
        --out "$dest/seen_$suite" --render-size "$RENDER" --fast-render --no-progress $EVAL_FLAGS \
        > "$OUT/logs/${name}_seen_$suite.log" 2>&1
    fi
  done
  kill $pid  # the launcher's child, not this shell's: wait for it to exit (at most 30 s)
  for _ in $(seq 150); do kill -0 $pid 2>/dev/null || break; sleep 0.2; done
}
eval_variant() {
  local seen=0
  [[ $1 == contextflow ]] && seen=$SEEN_TRIALS
  eval_ckpt "$OUT/ckpt/$1" "$OUT/eval/$1" "$TRIALS" "$seen"
}
curve_step() {  # success against training samples: one saved step of CURVE_VARIANT, held-out and seen tasks
  eval_ckpt "$OUT/ckpt/$CURVE_VARIANT/checkpoints/$1" "$OUT/curve/$CURVE_VARIANT/$1" "$CURVE_TRIALS" "$CURVE_TRIALS"
}

variant() { train_variant "$1" && eval_variant "$1"; }
bundle() {  # the servable files of a checkpoint (BUNDLE, default contextflow) become the default (~14 MB)
  mkdir -p checkpoints/default
  cp "$OUT/ckpt/${BUNDLE:-contextflow}"/{model.safetensors,config.json,norm_stats.json,split.json,train_config.json,loss.csv} \
    checkpoints/default/
}

for stage in $STAGES; do
  case $stage in
    collect) parallel collect_suite libero_object libero_spatial ;;
    demos) parallel demos_suite libero_object libero_spatial ;;
    train) parallel train_variant $VARIANTS ;;
    eval) parallel eval_variant $VARIANTS ;;
    variants) parallel variant $VARIANTS ;;  # train then evaluate each: the first results come early
    ckpt) eval_ckpt "$CKPT" "$OUT/eval_ckpt" "$TRIALS" "$SEEN_TRIALS" ;;
    curve) parallel curve_step ${CURVE_STEPS:-$(cd "$OUT/ckpt/$CURVE_VARIANT/checkpoints" && ls -d step_*)} ;;
    offline) timed offline "$BIN/python" -m bench.incontext.offline "$OUT" > "$OUT/logs/offline.log" 2>&1 ;;
    report) "$BIN/python" -m bench.incontext.report "$OUT" ;;
    bundle) bundle ;;
    *) echo "unknown stage $stage (collect demos train eval variants ckpt curve offline report bundle)" >&2; exit 2 ;;
  esac
done
