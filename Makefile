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

# Every installed backend in one table. The graph localizers train on the demo's six training
# scenes with a brief schedule (10 epochs at 1e-3 instead of the paper's 1e-4, the default);
# GRNN's GC module and Patch-NetVLAD fit their clusters and WPCA per map instead of training;
# CSMG trains 10 epochs (its paper's rate, 1e-3, is the default). The thesis's place classifiers
# fit on each map with fewer crops (bovw, transfer: 5 a view; geocnn, trained from scratch at
# 300 x 300: none, 6 epochs).
DEMO_BACKENDS := sad,hog,mlf,netvlad:kmeans,netvlad,netvlad:kmeans-pca512,patchnetvlad:5,csmg,tcgat,s2g,s2g+rrf,bovw,transfer,geocnn,goln,stgln,grnn
DEMO_BRIEF := $(foreach b,grnn goln stgln,--param $(b).epochs=10 --param $(b).lr=0.001) --param csmg.epochs=10 \
	--param tcgat.image_size=128 --param tcgat.epochs=2 --param tcgat.queries_per_epoch=240 \
	--param tcgat.pca_dim=256 --param bovw.augment=5 --param transfer.augment=5 \
	--param geocnn.augment=0 --param geocnn.epochs=6

demo: $(STAMP)
	$(BIN)/topocli simulate --preset demo --out demo/data --seed 0 --overwrite --preview
	$(BIN)/topocli compare demo/data --backends $(DEMO_BACKENDS) \
		--param patchnetvlad.train=false --param grnn.gc_train=false $(DEMO_BRIEF) \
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
