# `make install` (the .venv only), `make demo` and `make test`. Each creates .venv if missing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install demo test bench clean

# torch first, pinned to the CPU build that lies on the build machine's disk: an open range
# would pull a multi-GB CUDA build. On a GPU box, install your CUDA torch into .venv before `make`.
$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)
	@echo "installed: . $(VENV)/bin/activate, then sopd --help"

demo: $(STAMP)
	$(PY) -m sopd.cli demo

# `make test` leaves out the few multi-process end-to-end runs marked slow (the quick demo, DDP,
# FSDP, kill-and-resume, teacher restart, zenoh replicas killed under a run, `cluster up`, two
# served-teacher start-ups, the README's torchrun and pool journeys, the benchmarks' smoke runs at
# their smallest size; `make test` still runs every benchmark's --help): about 10 minutes of
# process starts on 2 cores. CI runs both (.ci/run); a plain `pytest` runs everything.
test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

# The slow runs include benchmarks/vs_trl.py's smoke run, which needs TRL (the bench extra; never
# a runtime dependency): installed here so that CI runs it rather than skipping it.
test-slow: $(STAMP)
	$(PY) -c "import trl" 2>/dev/null || $(PY) -m pip install -q -e '.[bench]'
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) benchmarks/serving_overhead.py
	$(PY) benchmarks/wire_size.py
	$(PY) benchmarks/step_time.py
	$(PY) benchmarks/divergence_memory.py
	@if $(PY) -c "import trl" 2>/dev/null; then $(PY) benchmarks/vs_trl.py; \
	else echo "benchmarks/vs_trl.py skipped: TRL is not installed (pip install -e '.[bench]')"; fi

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
