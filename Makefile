# Fresh-machine entry points (README): `make up` runs the whole system,
# `make test` sets up and runs the checks and the test suite.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup system-deps test lint up bench clean

# System packages the tests need and pip cannot install: Debian's chromium, for the viewer's
# headless browser test. Installed with apt-get when we are root and it is missing; otherwise
# the browser test fails with a one-line reason.
SYSTEM_PACKAGES ?= chromium

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

system-deps:
	@if command -v chromium >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing Debian packages: $(SYSTEM_PACKAGES)"; \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(SYSTEM_PACKAGES) >/dev/null) \
			|| echo "warning: could not install $(SYSTEM_PACKAGES); the browser test will fail"; \
	else \
		echo "note: chromium is missing and this is not root: the browser test will fail (apt-get install chromium)"; \
	fi

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy common services simulator moirs viewer design

test: system-deps lint
	$(BIN)/pytest -q

up: $(STAMP)
	$(BIN)/moirs up

bench: $(STAMP)
	for f in bench/bench_*.py; do $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
