# ReflectVLM services. `make run` and `make test` set everything up first.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.reflectvlm-installed
APT_PACKAGES := redis-server libegl1 libgl1-mesa-dri libegl-mesa0 docker-compose
# Only the tests need these: the viewer's pages are driven in a headless browser, and the
# Kubernetes manifests are rendered with kubectl (Debian's, where no other kubectl is installed).
TEST_APT_PACKAGES := chromium chromium-driver $(if $(shell command -v kubectl),,kubernetes-client)
# Headless MuJoCo rendering (EGL; Mesa's software renderer where there is no GPU).
MUJOCO_GL ?= egl
export MUJOCO_GL
# Extra pytest arguments, e.g. make test PYTEST_ARGS='-k actions'
PYTEST_ARGS ?=
# Benchmarks to run (names in bench/ without .py); all when empty.
BENCH ?=

.PHONY: help setup system-deps test run bench clean distclean

help:
	@echo "make run    set up, start the services, evaluate the shipped VLM (propose, reflect-sim, reflect-sim-untried) on 20 eval100 tasks"
	@echo "make test   set up, then run the tests"
	@echo "make setup  Debian packages ($(APT_PACKAGES)) and $(VENV) with the project installed"
	@echo "make bench  set up, then run the benchmarks in bench/ (BENCH='name ...' picks some)"
	@echo "make clean  remove caches and build leftovers; make distclean also removes $(VENV)"

setup: system-deps $(STAMP)

system-deps:
	@scripts/system_deps.sh $(APT_PACKAGES)

# Reinstalled only when a pyproject.toml changes (or the venv is new). The client package
# (clients/python: the wire models and HTTP clients the project depends on) is installed
# from the tree in the same pip command, editable, so no index is asked for it.
$(STAMP): pyproject.toml clients/python/pyproject.toml
	@scripts/make_venv.sh $(VENV)
	$(PY) -m pip install --quiet -e ./clients/python -e '.[test]'
	@touch $@

test: setup
	@scripts/system_deps.sh $(TEST_APT_PACKAGES)
	@scripts/ensure_redis.sh
	$(PY) -m pytest -q $(PYTEST_ARGS)

# The main job: start 2 sim workers and the VLM server (shipped model) as local
# services, evaluate propose, reflect-sim and reflect-sim-untried on the first 20 tasks of eval100, print the table.
run: setup
	$(VENV)/bin/reflectvlm eval --mode propose,reflect-sim,reflect-sim-untried --tasks eval100 --limit 20 --seeds 1 --concurrency 2 \
		--out runs/main-eval100

bench: setup
	@scripts/run_bench.sh $(PY) $(BENCH)

clean:
	find . -path ./$(VENV) -prune -o -type d \( -name __pycache__ -o -name .pytest_cache \) -print0 | xargs -0 rm -rf
	rm -rf build dist *.egg-info

distclean: clean
	rm -rf $(VENV)
