#!/usr/bin/env bash
# The model collection (topocli/collection, `topocli models`): every trainable backend trained on
# the default benchmark (`topocli simulate --preset default --seed 0`) with the protocol of
# docs/results.md's Table I, compared on its Test and Test-Ph sets, and added with a model card
# that records that row. Resumable: re-run after an interruption; a finished training is kept,
# an unfinished one continues from its last finished epoch, a model already in the collection is
# skipped. Measured on 2 cores with the features cached by an earlier run: grnn:l2xu 1,352 s,
# netvlad 758 s, stgln 2,447 s, goln 1,304 s beside other jobs; csmg (20 epochs, about 350 s
# each beside other jobs) and tcgat extract their own features first.
#
#   bash benchmarks/train_collection.sh [DATA=data/default] [RUNS=runs/collection] [NAMES...]
set -euo pipefail
DATA=${1:-data/default}
RUNS=${2:-runs/collection}
shift $(( $# < 2 ? $# : 2 ))
T=${TOPOCLI:-topocli}
# shellcheck source=train_lib.sh
source "$(dirname "$0")/train_lib.sh"

# name, backend spec, training arguments (the Table I protocol of each row)
MODELS=(
  "grnn-l2xu|grnn:l2xu|--param grnn.epochs=4 --param grnn.gc_train=false"
  "netvlad|netvlad|"
  "patchnetvlad|patchnetvlad:5|"
  "stgln|stgln|--param stgln.epochs=4"
  "goln|goln|--param goln.epochs=4"
  "csmg|csmg|"
  "tcgat|tcgat|--param tcgat.image_size=128"
)
wanted() { [ $# -le 1 ] && return 0; local n; for n in "${@:2}"; do [ "$n" = "$1" ] && return 0; done; return 1; }

for entry in "${MODELS[@]}"; do
  IFS='|' read -r name spec args <<<"$entry"
  wanted "$name" "$@" || continue
  if [ -f "$RUNS/$name.done" ]; then echo "models:$name is in the collection"; continue; fi
  run="$RUNS/$name"
  # shellcheck disable=SC2086
  train "$spec" "$name" $args
  # stored first (float16; int8 blocks for large matrices), then its card's row: the stored model compared on Test and Test-Ph
  # (with GC where the backend re-ranks: grnn's default row is w/ GC)
  $T models add "$name" --checkpoint "$run" --data-preset default --overwrite
  $T compare "$DATA" --set test,test-ph --backends "$spec" --checkpoint "$spec=models:$name" \
    --out "$RUNS/$name-eval" --overwrite 2>&1 | tee -a "$RUNS/$name.log"
  $T models add "$name" --checkpoint "$run" --results "$RUNS/$name-eval/results.json" \
    --row "$spec" --data-preset default --overwrite
  touch "$RUNS/$name.done"
done
$T models verify
