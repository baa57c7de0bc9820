# The two commands of the README:  `make demo` (main job) and `make test`.
# Each creates .venv inside the checkout and installs what it needs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= reports/env-demo

.PHONY: demo test test-slow bench calibrate data clean

$(STAMP): pyproject.toml packages/billiards_env/pyproject.toml packages/gnn_agent/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e packages/billiards_env -e packages/gnn_agent --group dev
	touch $(STAMP)

demo: $(STAMP)
	SDL_VIDEODRIVER=dummy $(VENV)/bin/billiards-env demo --out $(OUT)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	SDL_VIDEODRIVER=dummy $(PY) -m pytest

test-slow: $(STAMP)
	SDL_VIDEODRIVER=dummy $(PY) -m pytest -m slow

bench: $(STAMP)
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_datasets.py

data: $(STAMP)
	$(VENV)/bin/billiards-env generate --preset avoid-discrete --out data/avoid-discrete
	$(VENV)/bin/billiards-env generate --preset avoid-continuous --out data/avoid-continuous

calibrate: $(STAMP)
	$(PY) benchmarks/calibration.py

clean:
	rm -rf $(VENV) reports .pytest_cache
