# dronekt: every target is a thin wrapper over the `dronekt` command.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
CONFIG ?= default
SENSOR ?= rgbd
ARCH ?= nature_cnn
SEED ?= 0
EPISODES ?= 100
WORKERS ?= $(shell nproc 2>/dev/null || echo 2)
RUNS ?= runs
SOURCE ?= $(RUNS)/source/navigation-$(CONFIG)-s$(SEED)
DATASET ?= datasets/navigation-$(CONFIG)
PRETRAINED ?= $(RUNS)/pretrain/$(SENSOR)-$(ARCH)-$(CONFIG)-s$(SEED)
FINETUNED ?= $(RUNS)/finetune/$(SENSOR)-$(ARCH)-$(CONFIG)-s$(SEED)
DRONEKT := $(BIN)/dronekt

.PHONY: install test test-slow lint bench smoke source baseline collect pretrain finetune viz benchmark report schemas

install: $(VENV)/.installed
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# The CPU build first: a range that admits a newer torch would pull a CUDA build of several GB.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

test: install
	$(BIN)/pytest -q

test-slow: install
	$(BIN)/pytest -q -m slow

lint: install
	$(BIN)/ruff check pipeline viz tests

bench: install
	$(DRONEKT) bench env --config $(CONFIG)

source: install
	$(DRONEKT) train --task navigation --seed $(SEED) --config $(CONFIG) --out $(SOURCE)

baseline: install
	$(DRONEKT) train --task search-$(SENSOR) --seed $(SEED) --config $(CONFIG) \
		--out $(RUNS)/baseline/search-$(SENSOR)-$(CONFIG)-s$(SEED)

# The generated protobuf module is committed; this regenerates it (a test checks it is current).
schemas: install
	cd schemas && ../$(BIN)/python -m grpc_tools.protoc -I. --python_out=. dronekt.proto
