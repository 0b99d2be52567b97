# errloop — set-up and everyday commands. `make demo` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
export LSLAPICFG := $(CURDIR)/configs/lsl_api.cfg
export MUJOCO_GL ?= egl

.PHONY: demo test bench lint clean help

help:
	@echo "make demo   - install into .venv and run the full simulated session (configs/sim.toml)"
	@echo "make test   - install into .venv with test dependencies (and the missing system packages"
	@echo "              of tests/system-packages.txt, when permitted) and run the whole test suite,"
	@echo "              then install examples/errloop-boardamp and run its tests"
	@echo "make bench  - run the benchmarks (printed as tables)"
	@echo "make lint   - ruff over the code"

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip setuptools wheel

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/errloop run configs/sim.toml --report

# The example device package, installed as a user would (not editable), without the network.
EXAMPLE := examples/errloop-boardamp
$(VENV)/.installed-example: $(EXAMPLE)/pyproject.toml $(shell find $(EXAMPLE)/src -name '*.py') \
		$(VENV)/.installed-test
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation ./$(EXAMPLE)
	touch $@

# The Debian packages the tests need are listed in tests/system-packages.txt.
test: $(VENV)/.installed-test $(VENV)/.installed-example
	@$(PYTHON) tests/system_packages.py
	$(BIN)/python -m pytest
	cd $(EXAMPLE) && $(CURDIR)/$(BIN)/python -m pytest

bench: $(VENV)/.installed-test
	$(BIN)/python -m benchmarks

lint: $(VENV)/.installed-test
	$(BIN)/ruff check .

clean:
	rm -rf build dist *.egg-info runs .pytest_cache $(EXAMPLE)/build $(EXAMPLE)/src/*.egg-info
