#!/usr/bin/env bash
# The demo world with every trainable row trained on the spot instead of taken from the model
# collection (what `make demo` did before the collection existed): the graph localizers 10
# epochs at 1e-3 on the demo's six training scenes, NetVLAD 8 epochs, CSMG 10, TC-GAT 2 epochs
# of 240 triplets at 128² (PCA to 256), the place classifiers with fewer crops, on all seven
# evaluation sets. About 22 minutes on 2 cores (fresh clone, venv present).
#
#   bash benchmarks/demo_full.sh [OUT=demo-full]
set -euo pipefail
OUT=${1:-demo-full}
T=${TOPOCLI:-topocli}
B=sad,hog,mlf,netvlad:kmeans,netvlad,netvlad:kmeans-pca512,patchnetvlad:5,csmg,tcgat,s2g,s2g+rrf
B=$B,bovw,transfer,geocnn,goln,stgln,grnn
BRIEF=()
for b in grnn goln stgln; do BRIEF+=(--param "$b.epochs=10" --param "$b.lr=0.001"); done
BRIEF+=(--param csmg.epochs=10 --param tcgat.image_size=128 --param tcgat.epochs=2
  --param tcgat.queries_per_epoch=240 --param tcgat.pca_dim=256 --param bovw.augment=5
  --param transfer.augment=5 --param geocnn.augment=0 --param geocnn.epochs=6)
$T simulate --preset demo --out "$OUT/data" --seed 0 --overwrite --preview
$T compare "$OUT/data" --backends "$B" --param patchnetvlad.train=false \
  --param grnn.gc_train=false "${BRIEF[@]}" --out "$OUT/results" --overwrite --plot --grids 8 --html
