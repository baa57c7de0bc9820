# The two commands of the README:  `make demo` (main job) and `make test`.
# Each creates .venv inside the checkout and installs what it needs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= reports/env-demo

.PHONY: demo test lint bench calibrate clean

$(STAMP): pyproject.toml packages/billiards_env/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e packages/billiards_env --group dev
	touch $(STAMP)

demo: $(STAMP)
	SDL_VIDEODRIVER=dummy $(VENV)/bin/billiards-env demo --out $(OUT)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	SDL_VIDEODRIVER=dummy $(PY) -m pytest

bench: $(STAMP)
	$(PY) benchmarks/bench_env.py

calibrate: $(STAMP)
	$(PY) benchmarks/calibration.py

clean:
	rm -rf $(VENV) reports .pytest_cache
