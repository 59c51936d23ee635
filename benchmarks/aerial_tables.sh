#!/usr/bin/env bash
# Tables V-VI of the CSMG paper ("A Scene Graph Encoding and Matching Network for UAV Visual
# Localization") on the aerial world: R@1 / R@5 of csmg, its ablations (Fig. 11: csmg:global,
# csmg:semi), NetVLAD (trained and k-means) and Patch-NetVLAD-5, drone views against top-down tiles,
# on unseen worlds (test) and under the season and light change (test-shift). Trainings are skipped
# when their checkpoint exists.
#
#   bash benchmarks/aerial_tables.sh [DATA=data/aerial-default] [RUNS=runs/aerial]
#
# PNV=free uses training-free Patch-NetVLAD-5 (per-map k-means and WPCA) instead of training its
# NetVLAD on the training worlds (about 20 minutes on 2 cores).
set -euo pipefail
DATA=${1:-data/aerial-default}
RUNS=${2:-runs/aerial}
T=${TOPOCLI:-topocli}
mkdir -p "$RUNS"
[ -f "$DATA/dataset.json" ] || $T simulate --world aerial --preset default --out "$DATA" --seed 0
PNV=${PNV:-train}
TRAINED="csmg netvlad"
[ "$PNV" = train ] && TRAINED="$TRAINED patchnetvlad:5"
for b in $TRAINED; do
  d="$RUNS/${b%%:*}"
  [ -f "$d/config.json" ] || $T train --backend "$b" "$DATA" --out "$d" 2>&1 | tee "$d.log"
done
$T compare "$DATA" --set test,test-shift --format md --out "$RUNS/tables" --recall-set test \
  --backends hog,netvlad:kmeans,netvlad@trained,patchnetvlad:5,csmg:global,csmg:semi,csmg \
  --checkpoint csmg="$RUNS/csmg" --checkpoint netvlad@trained="$RUNS/netvlad" \
  $([ "$PNV" = train ] && echo --checkpoint patchnetvlad="$RUNS/patchnetvlad" \
    || echo --param patchnetvlad.train=false)
$T report "$RUNS/tables/results.json" --recall-set test-shift --format md > "$RUNS/tables/shift.md"
$T report "$RUNS/tables/results.json" --paired csmg,netvlad@trained > "$RUNS/tables/paired-csmg-netvlad.md"
$T report "$RUNS/tables/results.json" --paired csmg,csmg:semi > "$RUNS/tables/paired-csmg-semi.md"
$T report "$RUNS/tables/results.json" --paired csmg,csmg:global > "$RUNS/tables/paired-csmg-global.md"
