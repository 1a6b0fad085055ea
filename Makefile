# DHI: the two front-door commands are `make demo` and `make test`.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-fast serve bench lint format system-deps clean

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null || { echo "Python 3.11 is needed ($(PY) not found)"; exit 1; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# Debian packages the tests need (Blender, Xvfb, Tk, the GIMP chroot's tools).
# One package per line in scripts/debian-packages.txt; extra setup scripts in scripts/setup-*.sh.
system-deps:
	bash scripts/system-deps.sh $$(grep -v '^#' scripts/debian-packages.txt)
	@for s in scripts/setup-*.sh; do [ -e "$$s" ] || continue; bash "$$s" || exit 1; done

demo: $(STAMP)
	$(BIN)/python -m daemon.demo --out out

test: system-deps $(STAMP)
	bash scripts/setup-eval.sh  # after the venv: the FID/KID extra that eval tests use
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -m "not slow" tests
	$(BIN)/python -m pytest -m slow tests

test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" -x -q tests

serve: $(STAMP)
	$(BIN)/dhi serve

bench: $(STAMP)
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) out build *.egg-info
