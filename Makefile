# The two commands of the README:  `make demo` (main job) and `make test`.
# Each creates .venv inside the checkout and installs what it needs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= reports/demo

.PHONY: demo test test-slow bench calibrate data pretrained pretrained-pixel clean

$(STAMP): pyproject.toml packages/billiards_env/pyproject.toml packages/gnn_agent/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e packages/billiards_env -e packages/gnn_agent --group dev
	touch $(STAMP)

demo: $(STAMP)
	SDL_VIDEODRIVER=dummy $(VENV)/bin/billiards-env demo --out $(OUT)/env -q
	$(VENV)/bin/gnn-agent compare --quick --out $(OUT)

# The suite runs on every core (pytest-xdist), each worker on one torch thread (docs/design.md section 8).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1 $(PY) -m pytest -n auto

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

# The pretrained models shipped in the gnn-agent wheel: the default datasets without
# images, 10 minutes of training each (both at once on 2 cores), best test checkpoint.
pretrained: $(STAMP)
	for p in avoid-continuous avoid-discrete; do \
	  $(VENV)/bin/billiards-env generate --preset $$p --no-images --out data/$$p-states -q; done
	for p in avoid-continuous avoid-discrete; do \
	  $(VENV)/bin/gnn-agent train --data data/$$p-states --out runs/pretrained-$$p --epochs 40 \
	    --steps-per-epoch 1000 --batch-size 256 --rollout 1 --max-minutes 10 --threads 1 -q & done; wait
	for p in avoid-continuous avoid-discrete; do \
	  $(VENV)/bin/gnn-agent export --run runs/pretrained-$$p --name $$p; done

# The pretrained pixel models (docs/pixels.md; the shipped ones were trained by these settings): the image
# model on 200 + 50 sequences with frames, then the GNN on the states it infers from 1000 sequences (the
# state GNN's), batch 256, 40 x 1000 steps: discrete with the four-step loss (the tenth session's
# stages), continuous with a four-step loss whose rollout is fused with the inferred states (positions 0.9,
# velocities 0.5; the eleventh session's). Each image model is its 200-sequence
# run's (that run's GNN stage is not used). Hard mode (since the twenty-ninth session): its GNN trains on the
# states of one round of the joint objective, smoothed under a first GNN stage of 10 epochs. Discrete: the image model without the window (its run
# predates it); continuous: seed 1 (seed 0 left one slot on no ball).
# --starts 1: the shipped image models predate the starts (one run of --seed each).
pretrained-pixel: $(STAMP)
	for p in avoid-continuous avoid-discrete; do \
	  $(VENV)/bin/billiards-env generate --preset $$p --train 200 --test 50 --out data/$$p-pixels -q; \
	  $(VENV)/bin/billiards-env generate --preset $$p --train 1000 --test 50 --out data/$$p-pixels-1000 -q; done
	$(VENV)/bin/billiards-env generate --preset avoid-discrete --train 200 --test 50 --ball-colors same \
	  --out data/avoid-discrete-same-pixels -q
	$(VENV)/bin/billiards-env generate --preset avoid-discrete --train 1000 --test 50 --ball-colors same \
	  --out data/avoid-discrete-same-pixels-1000 -q
	$(VENV)/bin/gnn-agent train --model pixel --data data/avoid-discrete-pixels --out runs/pixel-avoid-discrete-200 \
	  --starts 1 --perception-steps 500 --eval-every 250 --epochs 1 --steps-per-epoch 1 --eval-windows 500 --threads 1 -q
	$(VENV)/bin/gnn-agent train --model pixel --data data/avoid-discrete-same-pixels \
	  --out runs/pixel-avoid-discrete-same-200 --starts 1 --perception-steps 600 --eval-every 150 --epochs 1 \
	  --steps-per-epoch 1 --eval-windows 500 --threads 1 -q
	$(VENV)/bin/gnn-agent train --model pixel --data data/avoid-continuous-pixels --out runs/pixel-avoid-continuous-200 \
	  --starts 1 --perception-steps 500 --eval-every 250 --epochs 1 --steps-per-epoch 1 --eval-windows 500 --seed 1 --threads 1 -q
	for p in avoid-continuous avoid-discrete avoid-discrete-same; do \
	  mkdir -p runs/pixel-$$p && cp -r runs/pixel-$$p-200/perception runs/pixel-$$p/; done
	$(VENV)/bin/gnn-agent train --model pixel --data data/avoid-discrete-pixels-1000 --out runs/pixel-avoid-discrete \
	  --resume --epochs 40 --steps-per-epoch 1000 --batch-size 256 --eval-windows 500 --threads 1 -q
	# hard mode: one round of the joint objective, under a GNN stage of 10 epochs (docs/pixels.md, "Joint objective")
	$(VENV)/bin/gnn-agent train --model pixel --data data/avoid-discrete-same-pixels-1000 --out runs/pixel-avoid-discrete-same \
	  --resume --epochs 40 --steps-per-epoch 1000 --batch-size 256 --eval-windows 500 --threads 1 -q \
	  --joint-rounds 1 --joint-first-epochs 10
	$(VENV)/bin/gnn-agent train --model pixel --data data/avoid-continuous-pixels-1000 --out runs/pixel-avoid-continuous \
	  --resume --epochs 40 --steps-per-epoch 1000 --rollout 4 --fuse-positions 0.9 --fuse-velocities 0.5 \
	  --batch-size 256 --eval-windows 500 --seed 1 --threads 1 --ball-contacts -q
	for p in avoid-continuous avoid-discrete avoid-discrete-same; do \
	  $(VENV)/bin/gnn-agent export --run runs/pixel-$$p --name $$p; done

clean:
	rm -rf $(VENV) reports .pytest_cache
