# tanklab: `make lab` runs the lab's main job, `make test` runs every check. Both set up first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup system-deps lab test test-fast lint types unit docs pictures bench clean pretrained

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --upgrade pip
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $@

system-deps:
	scripts/install-system-deps.sh

lab: setup
	$(BIN)/tanklab lab --speed 50 --episodes 12 --out out/lab --overwrite

lint: setup
	$(BIN)/ruff check src tests bench scripts examples

types: setup
	$(BIN)/mypy

# in parallel on every core (at most 4: each test starts servers of its own), the Ray tests one
# at a time (tests/conftest.py); the 20 slowest tests listed at the end
unit: setup system-deps
	$(BIN)/pytest -n auto --maxprocesses 4 --durations 20

test: lint types unit

# feedback within a minute or so: lint, types and the tests that start no server (marked `fast`)
test-fast: lint types
	$(BIN)/pytest -n auto --maxprocesses 4 -m fast -q

# the manual: the reference pages regenerated from the code, then the site built into site/
docs: setup
	$(BIN)/python -m tanklab.manual docs/reference
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

# the manual's pictures and shown output, from real runs: the lab, the study (about 25 min), the site
pictures: setup system-deps
	$(BIN)/python scripts/docs_pictures.py

bench: setup
	$(BIN)/python -m bench.run_all

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache

# the shipped pretrained agent, rebuilt from its seed (about 50 min on 2 cores; its card beside it)
pretrained: setup
	rm -rf src/rl_agent/pretrained/context-tuner.pt.work
	$(BIN)/rl-agent pretrain --out src/rl_agent/pretrained/context-tuner.pt --workers 2 --seed 0
	rm -rf src/rl_agent/pretrained/context-tuner.pt.work
