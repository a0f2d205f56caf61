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

# The server on the embedded default model (nano, trained on the synthetic world). SERVE_ARGS
# adds flags, for example SERVE_ARGS="--checkpoint RUN", "--onnx model.onnx" or "--runtime onnx".
SERVE_ARGS ?=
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
