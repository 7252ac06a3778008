# Fresh-machine entry points (README): `make up` runs the whole system,
# `make test` sets up and runs the checks and the test suite.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup system-deps test lint up bench clean test312 setup312

# System packages the tests need and pip cannot install: Debian's chromium, for the viewer's
# headless browser test. Installed with apt-get when we are root and it is missing; otherwise
# the browser test fails with a one-line reason.
SYSTEM_PACKAGES ?= chromium

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	@echo "compiling the planner's numba loops once for this machine (cached; 30-60 s the first time)"
	$(BIN)/python -m services.planner.warm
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

# pyzeros's codecs compile (25-40 s in a new venv) on the core the linters leave idle
test: system-deps $(STAMP)
	@$(BIN)/python -m tests.warm_codecs & warm=$$!; \
	$(MAKE) --no-print-directory lint; lint=$$?; \
	wait $$warm || echo "warning: pyzeros's codecs did not compile ahead; the first ROS 2 action test will"; \
	exit $$lint
	$(BIN)/pytest -q --durations=25

up: $(STAMP)
	$(BIN)/moirs up

bench: $(STAMP)
	for f in bench/bench_*.py; do $(BIN)/python $$f || exit 1; done

# Python 3.12 (ROS 2 Jazzy's): the fast tests, which start no process, in their own venv.
# pyenv's 3.12 when `python3.12` is not on the PATH (pyenv shims refuse versions not selected).
PYTHON312 ?= $(or $(shell command -v python3.12 >/dev/null 2>&1 && python3.12 -c 'print(1)' >/dev/null 2>&1 && echo python3.12),$(lastword $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12)),python3.12)
VENV312 ?= .venv312
FAST_TESTS_312 ?= tests/model/test_sequence.py tests/model/test_catalogue.py \
	tests/model/test_assembly.py tests/model/test_urdf.py tests/model/test_limits.py \
	tests/model/test_kinematics.py tests/fabric/test_messages.py tests/ros2/test_ros2_convert.py \
	tests/cli/test_cli_types.py

$(VENV312)/.installed: pyproject.toml
	test -x $(VENV312)/bin/python || $(PYTHON312) -m venv $(VENV312)
	$(VENV312)/bin/pip install -q --upgrade pip
	$(VENV312)/bin/pip install -q -e '.[dev]'
	touch $@

setup312: $(VENV312)/.installed

test312: $(VENV312)/.installed
	$(VENV312)/bin/python --version
	$(VENV312)/bin/pytest -q -m "not slow" -p no:cacheprovider $(FAST_TESTS_312)

clean:
	rm -rf $(VENV) $(VENV312) build *.egg-info
