# Two commands for a new user: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DATAGEN := $(VENV)/bin/datagen
DEMO ?= demo-out
# torch is pinned here: a bare `torch` would pull a multi-GB CUDA build.
TORCH ?= torch==2.13.0

.PHONY: install demo demo-train test bench mutants gpu learn clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check "$(TORCH)" -e ".[test,bench]"
	touch $@

demo: install
	$(DATAGEN) demo --out $(DEMO) --overwrite

demo-train: install
	$(DATAGEN) demo-train --out $(DEMO)-train --overwrite

test: install
	$(PY) -m pytest -q -n auto --dist loadgroup --no-loadscope-reorder --durations=15  # a process per core, a file per process, longest first (tests/conftest.py)

bench: install
	$(PY) bench/render.py
	$(PY) bench/pair.py
	$(PY) bench/loader.py
	$(PY) bench/scale.py
	$(PY) bench/pair_scale.py

mutants: install
	$(PY) bench/mutants.py --all

# On a CUDA machine: data, 200 steps at 128 px (bf16), a resume, an evaluation, the figures (< 8 min).
gpu: install
	PY=$(PY) sh bench/gpu.sh

# A CPU run that learns relative yaw, and its swapped / negated twins (~10 min on 2 quiet cores).
learn: install
	$(PY) bench/learn.py --out learn-out

clean:
	rm -rf $(DEMO) $(DEMO)-train learn-out .pytest_cache
