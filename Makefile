# The two jobs of the README, each setting up its own virtual environment first.
#   make serve   the main job (see README)
#   make test    ruff and the default test suite
VENV   ?= .venv
PYTHON ?= python3
BIN    := $(VENV)/bin
# torch and torchvision come from this machine's disk (a CPU-capable build; torchvision from
# PyPI does not import beside the small CPU-only torch 2.13.0 file).
TORCH  := torch==2.14.1 torchvision==0.29.1

.PHONY: install serve test test-all lint clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

# The server. Its default model is the embedded one; until the trained default model is built
# (see README, "Status"), it serves the nano variant with random weights: SERVE_ARGS overrides
# (for example SERVE_ARGS="--onnx model.onnx" or SERVE_ARGS="--checkpoint RUN").
SERVE_ARGS ?= --variant nano
serve: install
	$(BIN)/drivemamba serve $(SERVE_ARGS)

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow"

test-all: install
	$(BIN)/python -m pytest

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) build dist *.egg-info
