# One command each: `make demo` (set up + main job), `make test` (set up + tests).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet pip==26.3.1
	$(PY) -m pip install --quiet -c constraints.txt torch==2.13.0
	$(PY) -m pip install --quiet -c constraints.txt --build-constraint constraints.txt -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(PY) -m pipelines.evaluate checkpoints/cartpole-swingup --planner gradcem --episodes 1 \
		--frames runs/demo/gradcem-episode.png --json runs/demo/gradcem.json
	$(PY) -m pipelines.evaluate checkpoints/cartpole-swingup --planner cem --episodes 1 \
		--optim-steps 8 --no-warm-start --json runs/demo/cem.json
	$(PY) -m pipelines.evaluate checkpoints/cartpole-swingup-pixels --episodes 1 \
		--frames runs/demo/pixels-episode.png --json runs/demo/pixels.json
	$(PY) -m pipelines.toy --experiment dims --preset demo --out runs/demo/toy-dims
	$(PY) -m pipelines.toy --experiment obstacles --preset demo --out runs/demo/toy-obstacles

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	MPLBACKEND=Agg $(PY) -m pytest
