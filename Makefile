# Every target sets itself up: a fresh machine needs nothing but python3.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test test-slow test-all lint train reproduce reproduce-v2 ablation-v2 check-v2 pack-v2 reproduce-houses reproduce-houses-v2 demo bench bench-houses clean

# The exact versions in requirements.lock (those that made the shipped figures), within
# pyproject.toml's ranges; LOCK= (empty) installs the newest versions the ranges allow.
LOCK ?= -c requirements.lock
$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(LOCK) -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests experiments

# Two pytest workers, one test file each at a time (files share module fixtures):
# most tests wait on single-threaded XLA compiles, so two keep both cores busy.
TEST_WORKERS ?= 2

# `make test` is the tier for every change (under 10 minutes here); the slow tier holds
# the end-to-end commands, the multi-device and multi-process runs and the paper config's
# meta-step. CI (.ci/run) runs both.
test: $(STAMP) lint
	$(BIN)/pytest -n $(TEST_WORKERS) --dist loadfile -m "not slow"

test-slow: $(STAMP)
	$(BIN)/pytest -n $(TEST_WORKERS) --dist loadfile -m slow

test-all: test test-slow

# Data (if missing) -> MandRIL on the cpu config -> meta-test EVD beside scratch.
train: $(STAMP)
	$(BIN)/python experiments/spriteworld/quickstart.py

# The whole SpriteWorld experiment: every method at the config's seeds (SEEDS=0 for
# one), every demo count, pooled tables, plots, the results page. Resumes where it
# stopped; each evaluated seed is kept in docs/results/spriteworld-seeds, and a seed
# kept there is reused (remove its file to recompute it), so it completes in parts.
SEEDS ?=
reproduce: $(STAMP)
	$(BIN)/python experiments/spriteworld/reproduce.py --keep docs/results/spriteworld-seeds \
		--page docs/results/spriteworld.md $(if $(SEEDS),--seeds $(SEEDS))

# Protocol v2 (docs/protocol.md): the same experiment with every method tuned alike.
# Its parts are kept in docs/results/spriteworld-seeds/v2; `make pack-v2` packs the runs
# still needed (stop the training first) so that another machine resumes them.
# Its page, docs/results/spriteworld-v2.md, gives v1's figures beside v2's in one table.
V2 := --config cpu_v2 --keep docs/results/spriteworld-seeds/v2 --out runs/spriteworld-v2
reproduce-v2: $(STAMP)
	$(BIN)/python experiments/spriteworld/reproduce.py $(V2) $(if $(SEEDS),--seeds $(SEEDS)) \
		--page docs/results/spriteworld-v2.md --versus docs/results/spriteworld.json

# The D_test ablation of docs/ablations.md: the paper's own MandRIL (D_tr and D_test
# sampled demos) at seed 0 with mandril_demos' tuned pick, beside mandril_demos.
ablation-v2: $(STAMP)
	$(BIN)/python experiments/spriteworld/reproduce.py $(V2) --ablation d_test

# The golden check of a kept v2 cell: seed 0's CELL (RUN:DEMOS) recomputed from its run's
# checkpoint (unpacked from the carried packs) and compared bitwise; exit 1 if it differs.
CELL ?= mandril_demos:1
check-v2: $(STAMP)
	$(BIN)/python experiments/spriteworld/reproduce.py $(V2) --check-cell $(CELL)

pack-v2: $(STAMP)
	$(BIN)/python experiments/spriteworld/reproduce.py $(V2) --pack

# The Houses experiment (Table 5's layout, the config's 3 seeds, every method, every
# TEST and UNSEEN HOUSES environment; houses_cpu config). Resumes where it stopped.
reproduce-houses: $(STAMP)
	$(BIN)/python experiments/houses/reproduce.py --page docs/results/houses.md \
		--json docs/results/houses.json --keep docs/results/houses-seeds

# Houses under protocol v2 (every method's step cap 100, extended in rate and steps).
reproduce-houses-v2: $(STAMP)
	$(BIN)/python experiments/houses/reproduce.py --config houses_cpu_v2 \
		--keep docs/results/houses-seeds/v2 --out runs/houses-v2 \
		--page docs/results/houses-v2.md --json docs/results/houses-v2.json \
		--versus docs/results/houses.json

demo: $(STAMP)
	$(BIN)/jmandril demo planner --out runs/planner-demo

bench: $(STAMP)
	$(BIN)/jmandril bench planner --json

bench-houses: $(STAMP)
	$(BIN)/jmandril bench houses --json

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .cache
