# Two commands on a fresh machine: `make demo` and `make test`. Each creates .venv when it is
# missing and installs the pinned dependencies (constraints.txt) it needs.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip --disable-pip-version-check -q
STAMP  := $(VENV)/.installed-all

.PHONY: demo test lint typecheck pytest venv lock clean bench table

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) (Python 3.11) on PATH, or set PYTHON=..."; exit 1; }
	$(PYTHON) -m venv $(VENV)

# MAVProxy, the ground station of the GCS tests, without the dependencies of its 3-D map
# module (vtk, opencv: ~850 MB) that a console ground station never imports
GCS_PKGS := MAVProxy pynmeagps defusedxml

$(STAMP): $(PY) pyproject.toml constraints.txt
	$(PIP) install -c constraints.txt -e '.[all]'
	$(PIP) install -c constraints.txt --no-deps $(GCS_PKGS)
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/udt-sitl demo

lint: $(STAMP)
	$(VENV)/bin/ruff check udt_sitl firmware_interface sim tools tests
	$(VENV)/bin/ruff format --check udt_sitl firmware_interface sim tools tests

typecheck: $(STAMP)
	$(VENV)/bin/mypy

pytest: $(STAMP)
	$(VENV)/bin/pytest -q -ra

test: lint typecheck pytest

bench: $(STAMP)
	$(PY) tools/bench_plant.py
	$(PY) tools/bench_stack.py

lock: $(STAMP)
	$(PIP) freeze --exclude-editable | sed '1i # Pinned versions for every install the Makefile does (pip install -c constraints.txt).\n# Regenerate with: make lock' > constraints.txt

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .ruff_cache .pytest_cache
