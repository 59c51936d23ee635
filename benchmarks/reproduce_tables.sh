#!/usr/bin/env bash
# Table I and Table II of the MAV paper (Felicioni et al., "Vision-based Topological Localization
# for MAVs") on the default benchmark: every training, then one comparison, with 95 % intervals and
# paired tests. Each training is resumable (re-run this script after an
# interruption: finished checkpoints are kept, an unfinished training continues from its last
# epoch). On 2 cores: about 100 min per graph-localizer training (20 epochs × ~300 s), so plan on a
# day for all of them.
#
#   bash benchmarks/reproduce_tables.sh [DATA=data/default] [RUNS=runs/tables]
set -euo pipefail
DATA=${1:-data/default}
RUNS=${2:-runs/tables}
T=${TOPOCLI:-topocli}
# shellcheck source=train_lib.sh
source "$(dirname "$0")/train_lib.sh"
# GRNN's GC module fits its clusters and WPCA per map (gc_train=false), as the training-free
# Patch-NetVLAD rows do, instead of a second NetVLAD training on 40,000 frames
G="--set gc_train=false"
# Table I rows that learn (GOLN is the paper's: GRNN without MLF, TC, GC = Table II's base row)
train grnn grnn $G
train stgln stgln
train goln goln
# Table II ablations; the base row (no MLF, TC, GC) is the goln row — the same network trained
# the same way, which tests/test_graph_baselines.py shows predicts exactly what grnn:base does
train grnn:mlf grnn-mlf $G
train grnn:tc grnn-tc $G
# model-fidelity hypotheses (not the paper's model)
train grnn:l2 grnn-l2 $G
train grnn:place grnn-place $G
train grnn:xu grnn-xu $G

$T compare "$DATA" --format md --plot --out "$RUNS/table1" \
  --backends sad,hog,mlf,netvlad:kmeans,netvlad,netvlad:kmeans-pca512,patchnetvlad:5,goln,stgln,grnn:nogc,grnn:sgc,grnn \
  --param patchnetvlad.train=false \
  --checkpoint grnn="$RUNS/grnn" --checkpoint goln="$RUNS/goln" --checkpoint stgln="$RUNS/stgln"
$T report "$RUNS/table1/results.json" --paired grnn,netvlad > "$RUNS/table1/paired-grnn-netvlad.md"
$T report "$RUNS/table1/results.json" --paired grnn,patchnetvlad:5 > "$RUNS/table1/paired-grnn-pnv.md"
$T compare "$DATA" --format md --out "$RUNS/table2" \
  --backends goln,grnn:mlf,grnn:tc,grnn:nogc,grnn,grnn:l2,grnn:place,grnn:xu \
  --checkpoint goln="$RUNS/goln" --checkpoint grnn:mlf="$RUNS/grnn-mlf" \
  --checkpoint grnn:tc="$RUNS/grnn-tc" --checkpoint grnn="$RUNS/grnn" \
  --checkpoint grnn:l2="$RUNS/grnn-l2" --checkpoint grnn:place="$RUNS/grnn-place" \
  --checkpoint grnn:xu="$RUNS/grnn-xu"
$T report "$RUNS/table2/results.json" --switches MLF=mlf,TC=temporal,GC=rerank!=none
