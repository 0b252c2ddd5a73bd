# make demo: build + trace the bundled scene with every method; make test: the test suite.
# Both create .venv (python3 -m venv) and install bvhcl with its extras when missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.bvhcl-installed
export POCL_DEVICES ?= pthread basic

.PHONY: demo test test-fast bench bench-quick stress install clean

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test,bench]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m bvhcl demo

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not oclgrind"

bench: $(STAMP)
	$(PY) -m bvhcl bench --out bench/results

bench-quick: $(STAMP)
	$(PY) -m bvhcl bench --quick --out out/bench-quick

stress: $(STAMP)
	$(PY) -m bvhcl stress

clean:
	rm -rf $(VENV) build dist *.egg-info out
