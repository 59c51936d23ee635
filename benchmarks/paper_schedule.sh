#!/usr/bin/env bash
# The trained rows at their papers' schedules, on the default benchmark:
#   GRNN (Felicioni et al., "Vision-based Topological Localization for MAVs", §III-C2): Adam,
#     lr 1e-4, x0.7 every 20 of 80 epochs, weight decay 0.001 — grnn's defaults with epochs=80
#     (the decay step is epochs / 4); the GC module fits its clusters and WPCA on each map;
#   TC-GAT's decisive run (256 x 256 inputs, no PCA before the graph) at its paper's 60 epochs.
# Every training is resumable: re-run the script after an interruption and an unfinished
# training continues from its last finished epoch; finished checkpoints are kept. Then one
# comparison of GRNN against NetVLAD on the same frames (paired tests) beside the 4-epoch and
# 20-epoch rows of docs/results.md. On 2 cores a GRNN epoch takes about 250 s: 80 epochs are
# about 5.5 hours of the machine.
#
#   bash benchmarks/paper_schedule.sh [DATA=data/default] [RUNS=runs/paper]
set -euo pipefail
DATA=${1:-data/default}
RUNS=${2:-runs/paper}
T=${TOPOCLI:-topocli}
# shellcheck source=train_lib.sh
source "$(dirname "$0")/train_lib.sh"
train grnn grnn-80 --param grnn.epochs=80 --param grnn.gc_train=false
train tcgat tcgat-256 --param tcgat.image_size=256 --param tcgat.pca_dim=0 --param tcgat.epochs=60

SETS=test,test-ph,tr-t,tr-a,test-night,test-season,test-shift
$T compare "$DATA" --set "$SETS" --format md --plot --out "$RUNS/table1" --overwrite \
  --backends netvlad:kmeans,netvlad,grnn:nogc,grnn:sgc,grnn,tcgat \
  --checkpoint grnn="$RUNS/grnn-80" --checkpoint tcgat="$RUNS/tcgat-256"
for pair in grnn,netvlad grnn,netvlad:kmeans grnn:nogc,netvlad; do
  $T report "$RUNS/table1/results.json" --paired "$pair"
done
