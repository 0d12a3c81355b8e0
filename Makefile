# Every target does its own set-up on a fresh machine.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PYTHON ?= python3

.PHONY: setup test demo bench docs clean

setup: $(STAMP)
	@scripts/ensure-libusb.sh

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,bench]'
	@touch $(STAMP)

test: setup
	$(PY) -m pytest -q

demo: setup
	$(VENV)/bin/servct-reg demo --out demo-output --force

bench: setup
	$(PY) benchmarks/run.py

docs: setup
	$(PY) examples/make_figures.py --out docs/figures

clean:
	rm -rf demo-output bench-output .pytest_cache
