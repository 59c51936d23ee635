# The README's two commands: `make demo` (main job) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test mutation lint format clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

# Every installed backend in one table, on the demo world (not the collection's training data)'s
# evaluation sets. The trained rows come from the model collection (topocli/collection, trained
# on the default benchmark by benchmarks/train_collection.sh): NetVLAD, Patch-NetVLAD, GRNN w/ GC
# (grnn:l2xu), ST-GLN, GOLN, CSMG and TC-GAT. GRNN's GC module and the training-free NetVLAD
# rows fit their clusters and WPCA per map (brief: on 5,000 samples, not 20,000; the two share
# each map's fit); the thesis's place classifiers fit on each map with few crops (bovw,
# transfer: 2 a view; geocnn, from scratch at 300 x 300: none, 2 epochs). The
# train-everything run of the demo world is benchmarks/demo_full.sh (22 minutes).
DEMO_BACKENDS := sad,hog,mlf,netvlad:kmeans,netvlad@trained,netvlad:kmeans-pca512,patchnetvlad:5,csmg,tcgat,s2g,s2g+rrf,bovw,transfer,geocnn,goln,stgln,grnn:l2xu
DEMO_SETS := test,test-ph,test-night,test-season,test-shift
DEMO_MODELS := --checkpoint netvlad@trained=models:netvlad --checkpoint grnn:l2xu=models:grnn-l2xu \
	--checkpoint stgln=models:stgln --checkpoint goln=models:goln \
	--checkpoint patchnetvlad:5=models:patchnetvlad --checkpoint csmg=models:csmg \
	--checkpoint tcgat=models:tcgat
DEMO_BRIEF := --param bovw.augment=2 --param transfer.augment=2 \
	--param geocnn.augment=0 --param geocnn.epochs=2 \
	--param netvlad:kmeans-pca512.pca_samples=5000 --param grnn:l2xu.gc_pca_samples=5000

demo: $(STAMP)
	$(BIN)/topocli simulate --preset demo --out demo/data --seed 0 --overwrite --preview
	$(BIN)/topocli compare demo/data --set $(DEMO_SETS) --backends $(DEMO_BACKENDS) \
		$(DEMO_MODELS) $(DEMO_BRIEF) \
		--out demo/results --overwrite --plot --grids 8 --html

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

# Mutation testing of the method and metric modules (hours on two cores; not in CI):
# make mutation GROUPS=metrics,rerank runs some groups only (docs/testing.md).
GROUPS ?= metrics,rerank,temporal,features,methods,plugins
mutation: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[mutation]'
	$(BIN)/python benchmarks/mutation.py --groups $(GROUPS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) demo runs .mutation
