# The two jobs of the README, each setting up its own virtual environment first.
#   make serve   the main job (see README)
#   make test    ruff and the default test suite
VENV   ?= .venv
PYTHON ?= python3
BIN    := $(VENV)/bin
# torch 2.14.1 is the CUDA build (it runs on the CPU; ~5.5 GB with its nvidia wheels). pip takes
# it from this machine's wheel mirror where there is one, else from PyPI. torchvision from PyPI
# does not import beside the small CPU-only torch 2.13.0 file, so that one is not used.
TORCH  := torch==2.14.1 torchvision==0.29.1

.PHONY: install install-server serve test test-all lint clean

install: $(VENV)/.installed-dev
install-server: $(VENV)/.installed-server

$(VENV)/.torch:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH)
	touch $@

$(VENV)/.installed-server: $(VENV)/.torch pyproject.toml Makefile
	$(BIN)/python -m pip install --quiet -e ".[server]"
	touch $@

$(VENV)/.installed-dev: $(VENV)/.torch pyproject.toml Makefile
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

# The server on the embedded default model (nano, trained on the synthetic world). SERVE_ARGS
# adds flags, for example SERVE_ARGS="--checkpoint RUN", "--onnx model.onnx" or "--runtime onnx".
SERVE_ARGS ?=
serve: install-server
	$(BIN)/drivemamba serve $(SERVE_ARGS)

test: install
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -m "not slow"

test-all: install
	$(BIN)/python -m pytest

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) build dist *.egg-info
