# dronekt: every target is a thin wrapper over the `dronekt` command.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
CONFIG ?= default
SENSOR ?= rgbd
ARCH ?= nature_cnn
SEED ?= 0
EPISODES ?= 300
WORKERS ?= $(shell nproc 2>/dev/null || echo 2)
RUNS ?= runs
SOURCE ?= $(RUNS)/source/navigation-$(CONFIG)-s$(SEED)
# The source trains on past the stopping rule, as the grid's does (config.SOURCE_SUCCESS_THRESHOLD):
# a better teacher makes better pre-trained agents (reports/lab/dagger.md, "A better teacher").
SOURCE_THRESHOLD ?= 0.96
# Named by its source agent, which also gives the block of collection seeds.
DATASET ?= datasets/navigation-$(CONFIG)-s$(SEED)
PRETRAINED ?= $(RUNS)/pretrain/$(SENSOR)-$(ARCH)-$(CONFIG)-s$(SEED)
FINETUNED ?= $(RUNS)/finetune/$(SENSOR)-$(ARCH)-$(CONFIG)-s$(SEED)
DRONEKT := $(BIN)/dronekt

.PHONY: install test test-slow lint speed speed-ppo smoke source baseline collect pretrain finetune viz figures benchmark \
	ladder report schemas

install: $(VENV)/.installed
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# The CPU build first: a range that admits a newer torch would pull a CUDA build of several GB.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev,ray]"
	touch $@

test: install
	$(BIN)/pytest -q

test-slow: install
	$(BIN)/pytest -q -m slow

lint: install
	$(BIN)/ruff check .
	$(BIN)/lint-imports

speed: install
	$(DRONEKT) speed env --config $(CONFIG)

speed-ppo: install
	$(DRONEKT) speed ppo --task search-$(SENSOR) --config $(CONFIG)

source: install
	$(DRONEKT) train --task navigation --seed $(SEED) --config $(CONFIG) --success-threshold $(SOURCE_THRESHOLD) \
		--out $(SOURCE)

baseline: install
	$(DRONEKT) train --task search-$(SENSOR) --seed $(SEED) --config $(CONFIG) \
		--out $(RUNS)/baseline/search-$(SENSOR)-$(CONFIG)-s$(SEED)

# The generated protobuf module is committed; this regenerates it (a test checks it is current).
schemas: install
	cd schemas && ../$(BIN)/python -m grpc_tools.protoc -I. --python_out=. dronekt.proto

# The three phases; each trains what it needs first if it is not there (the source, a dataset, ...).
$(SOURCE)/model.zip:
	$(DRONEKT) train --task navigation --seed $(SEED) --config $(CONFIG) --success-threshold $(SOURCE_THRESHOLD) \
		--out $(SOURCE)

collect: install $(SOURCE)/model.zip
	$(DRONEKT) collect --source $(SOURCE) --seed $(SEED) --episodes $(EPISODES) --workers $(WORKERS) --out $(DATASET) \
		--resume

$(DATASET)/manifest.json:
	$(MAKE) collect

pretrain: install $(DATASET)/manifest.json
	$(DRONEKT) pretrain --dataset $(DATASET) --sensor $(SENSOR) --arch $(ARCH) --seed $(SEED) --out $(PRETRAINED) \
		--resume

$(PRETRAINED)/model.zip:
	$(MAKE) pretrain

finetune: install $(PRETRAINED)/model.zip
	$(DRONEKT) finetune --pretrained $(PRETRAINED) --seed $(SEED) --out $(FINETUNED) --config $(CONFIG) --resume

# The whole chain on the tiny config, in SMOKE_DIR or else one new temporary folder (part of the test
# suite). One shell runs the recipe, so every phase sees the same folder.
smoke: install
	@set -e; dir="$(SMOKE_DIR)"; [ -n "$$dir" ] || dir="$$(mktemp -d -t dronekt-smoke-XXXXXX)"; \
	$(DRONEKT) train --task navigation --config tiny --max-steps 512 --out $$dir/source --no-progress; \
	$(DRONEKT) collect --source $$dir/source --episodes 8 --workers $(WORKERS) --out $$dir/dataset --no-progress; \
	$(DRONEKT) dataset validate $$dir/dataset; \
	$(DRONEKT) pretrain --dataset $$dir/dataset --sensor $(SENSOR) --max-epochs 3 --eval-episodes 5 \
		--out $$dir/pretrain --no-progress; \
	$(DRONEKT) finetune --pretrained $$dir/pretrain --config tiny --max-steps 256 --out $$dir/finetune --no-progress; \
	$(DRONEKT) evaluate $$dir/finetune --episodes 5; \
	echo "smoke: every phase ran; outputs in $$dir"

viz: install
	mkdir -p recordings
	$(DRONEKT) viz episode $(DATASET) --episode 0 1 2 --out recordings/dataset-episodes.rrd
	$(DRONEKT) viz rollout $(SOURCE) --episodes 3 --out recordings/source-rollouts.rrd
	@if [ -f $(FINETUNED)/model.zip ]; then \
		$(DRONEKT) viz rollout $(FINETUNED) --episodes 3 --out recordings/finetuned-$(SENSOR)-rollouts.rrd; fi
	@if [ -f $(FINETUNED)/progress.csv ]; then \
		$(DRONEKT) viz curves $(FINETUNED) --title "Phase 3, $(SENSOR)" --out recordings/finetune-curves.png; fi

# The pictures in docs/, from the current code: the world, and the curves of the navigation source.
figures: install $(SOURCE)/model.zip
	$(DRONEKT) viz world --out docs/world.png
	$(DRONEKT) viz curves $(SOURCE) --title "navigation from scratch (the source), seed $(SEED)" \
		--out docs/curves-navigation.png

SEEDS ?= 3
benchmark: install
	$(DRONEKT) benchmark run --seeds $(SEEDS) --config $(CONFIG)

# One rung of the ladder of worlds (reports/lab/ladder.md): PPO from scratch against the best transfer
# method, in a world of its own (LEVEL=medium|hard), its results under reports/ladder/LEVEL.
LEVEL ?= hard
ladder: install
	$(DRONEKT) benchmark run --seeds $(SEEDS) --config $(LEVEL) --methods baseline dagger \
		--runs runs/ladder/$(LEVEL) --results reports/ladder/$(LEVEL)

report: install
	$(DRONEKT) benchmark report
