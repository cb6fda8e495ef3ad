# actvla — the two commands a new machine needs are `make demo` and `make test`.
SHELL := /bin/bash
# The first Python 3.12 that actually runs (a pyenv shim named python3.12 may exist and fail).
PYTHON312 ?= $(shell for p in $$(ls -d $(HOME)/.pyenv/versions/3.12*/bin/python3.12 2>/dev/null) python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV := .venv
SETUP_FREE_GB ?= 10
BIN := $(VENV)/bin
WORKSPACE ?= workspace
# WORKSPACE may be relative (to the checkout) or absolute; the caches below need its absolute path.
WORKSPACE_DIR = $(abspath $(WORKSPACE))
# Mesa EGL / OSMesa for headless rendering; FFmpeg 5 shared libraries for torchcodec, LeRobot's default video
# decoder (without them it prints a traceback on import and falls back to PyAV)
APT_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 \
	libavutil57 libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6 libswresample4
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE := 1
export HF_DATASETS_CACHE := $(WORKSPACE_DIR)/.cache/hf-datasets
export PREFECT_HOME ?= $(WORKSPACE_DIR)/.prefect
export PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS ?= 180

.PHONY: setup apt demo test bench audit originals clean-workspace server worker deploy run pipeline headline

## Debian packages for headless rendering (Mesa EGL / OSMesa); a no-op when present.
apt: $(VENV)/.apt-stamp
$(VENV)/.apt-stamp: Makefile
	@mkdir -p $(VENV)
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing \
	    >$(VENV)/apt-install.log || { cat $(VENV)/apt-install.log; exit 1; }; \
	fi
	@touch $@

## The virtual environment with every dependency (Python 3.12).
setup: $(VENV)/.installed
$(VENV)/.installed: pyproject.toml plugins/lerobot_policy_actvla/pyproject.toml | $(VENV)/.apt-stamp
	@test -n "$(PYTHON312)" || { echo "error: Python 3.12 not found; install it (e.g. pyenv install 3.12) or set PYTHON312=/path/to/python3.12"; exit 1; }
	@# the environment takes about 8 GB (PyTorch's CUDA wheels, the only Linux build on PyPI, are 3.3 GB of it)
	@test -x $(BIN)/python || { free=$$(df -Pk . | awk 'NR==2 {print int($$4 / 1048576)}'); \
	  [ "$$free" -ge $(SETUP_FREE_GB) ] || { echo "error: $$free GB free on the disk holding $(CURDIR); the virtual \
	environment needs about $(SETUP_FREE_GB) GB: free some space, or set SETUP_FREE_GB=0 to try anyway"; exit 1; }; }
	@test -x $(BIN)/python || $(PYTHON312) -m venv $(VENV)
	$(BIN)/pip install -q -U pip
	$(BIN)/pip install -q -e '.[dev]'
	@# the camera-only VLA as the LeRobot policy type actvla_camera, for lerobot-train / lerobot-eval (docs/lerobot.md)
	$(BIN)/pip install -q -e plugins/lerobot_policy_actvla
	@# robosuite's defaults as its private macro file: without one it nags on every import
	@site=$$($(BIN)/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"); \
	  test -f $$site/robosuite/macros_private.py || cp $$site/robosuite/macros.py $$site/robosuite/macros_private.py
	@touch $@

## The main job on the embedded default preset: the act-pipeline flow without a server (the method at small
## scale, ~10 min on 2 cores: arms (a) and (c) on a held-out composition, table, plot and before/after video in
## $(WORKSPACE)/pipeline/), then the audit (0 training episodes on an evaluated scene). Console: progress bars,
## a line per stage and the table; library output goes to $(WORKSPACE)/logs/pipeline.log (VERBOSE=1 shows it too).
demo: setup
	@mkdir -p "$$PREFECT_HOME"  # Prefect warns on import when its home is missing
	$(BIN)/python -m flows.pipeline --preset default --workspace $(WORKSPACE) $(if $(VERBOSE),--verbose)
	$(BIN)/actvla --workspace $(WORKSPACE) audit

SUITE ?= libero_goal
EPISODES ?= 10
originals: setup
	$(BIN)/actvla --workspace $(WORKSPACE) originals --suite $(SUITE) --episodes $(EPISODES)

audit: setup
	$(BIN)/actvla --workspace $(WORKSPACE) audit

test: setup
	$(BIN)/python -m pytest tests -q

## Benchmarks (minutes each; results land in docs/benchmarks.json and docs/benchmarks.md).
BENCHES := demonstrator recording render train evaluation synthesis
bench: setup
	for b in $(BENCHES); do $(BIN)/python bench/bench_$$b.py || exit 1; done

## Orchestration (deployments/README.md): a local Prefect server (database under
## $(WORKSPACE)/.prefect), a process worker, the deployments of deployments/prefect.yaml,
## a deployment run that waits for its end, and the pipeline flow without any server.
PREFECT_PORT ?= 4200
DEPLOYMENT ?= act-pipeline/default
PRESET ?= default
PREFECT_ENV = ACTVLA_PREFECT_PORT=$(PREFECT_PORT)

server: setup
	$(PREFECT_ENV) deployments/server.sh

worker: setup
	$(PREFECT_ENV) deployments/worker.sh

deploy: setup
	$(PREFECT_ENV) deployments/deploy.sh

run: setup
	$(PREFECT_ENV) deployments/run.sh '$(DEPLOYMENT)' $(RUN_ARGS)

## RUNNER=threads|processes|dask (and DASK_ADDRESS=tcp://host:8786) picks the steered shards' task runner.
pipeline: setup
	$(BIN)/python -m flows.pipeline --preset $(PRESET) --workspace $(WORKSPACE) \
	  $(if $(RUNNER),--runner $(RUNNER)) $(if $(DASK_ADDRESS),--dask-address $(DASK_ADDRESS))

## The headline comparison, every arm and training seed, without a server (HEADLINE=smoke: minutes);
## results in $(WORKSPACE)/headline/ (results.json, headline.md, headline.png).
HEADLINE ?= paper
headline: setup
	$(BIN)/python -m flows.headline --preset $(HEADLINE) --workspace $(WORKSPACE)
	$(BIN)/actvla --workspace $(WORKSPACE) audit

clean-workspace:
	rm -rf $(WORKSPACE)
