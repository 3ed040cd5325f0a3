# vfjax: the two commands of the README are `make demo` and `make test`; both set up first.
SHELL := /bin/bash
VENV ?= .venv
BIN := $(VENV)/bin
UV_VERSION := 0.13.8
STAMP := $(VENV)/.setup-done
# uv syncs the environment that BIN names (VENV=DIR make setup works on DIR).
export UV_PROJECT_ENVIRONMENT := $(VENV)
# uv at the pinned version: on PATH, else as a module of python3; installed with pip if neither
# (on a system Python that refuses pip installs (PEP 668), with --break-system-packages).
HAVE_UV = { uv --version 2>/dev/null | grep -q "uv $(UV_VERSION)" || python3 -m uv --version 2>/dev/null | grep -q "uv $(UV_VERSION)"; }
INSTALL_UV = $(HAVE_UV) || python3 -m pip install --quiet "uv==$(UV_VERSION)" || python3 -m pip install --quiet --break-system-packages "uv==$(UV_VERSION)"
UV = $$(uv --version 2>/dev/null | grep -q "uv $(UV_VERSION)" && echo uv || echo python3 -m uv)
# Keep every step offline once installed: weights and data come from local paths only.
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export HF_DATASETS_OFFLINE := 1
export WANDB_MODE := disabled
export MPLBACKEND := Agg
# Headless MuJoCo rendering on the CPU (Mesa's EGL); mujoco reads it at its first import.
export MUJOCO_GL ?= egl

.PHONY: setup setup-jax setup-client setup-gpu test test-fast test-long lint format demo bench bench-gpu clean

setup: $(STAMP)

# Everything but CUDA JAX (the `gpu` extra: `make setup-gpu`): the JAX side, the PyTorch side
# (torch, lerobot, transformers), the simulator, dev tools. System packages (FFmpeg for
# torchcodec, Mesa/EGL for MuJoCo rendering, Chromium for the browser tests, driven by Playwright)
# via apt as root.
# --compile-bytecode: every package's bytecode is written as it installs. Where
# PYTHONDONTWRITEBYTECODE is set (as in many containers) Python would otherwise compile torch,
# transformers and jax from source in every process it starts (measured: the imports of
# `vf serve` took 31 s of CPU without the bytecode and 12 s with it).
$(STAMP): pyproject.toml uv.lock
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  need=""; for p in ffmpeg libegl1 libegl-mesa0 libgl1 libosmesa6 chromium; do dpkg -s $$p >/dev/null 2>&1 || need="$$need $$p"; done; \
	  python3 -m pip --version >/dev/null 2>&1 || $(HAVE_UV) || need="$$need python3-pip"; \
	  if [ -n "$$need" ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$need; fi; \
	else echo "not root: skipping apt packages (ffmpeg libegl1 libegl-mesa0 libgl1 libosmesa6 chromium); install them yourself"; fi
	@$(INSTALL_UV)
	$(UV) sync --frozen --compile-bytecode --all-extras --no-extra gpu
	@touch $@

# The same plus CUDA JAX for an NVIDIA GPU: the `gpu` extra (jax[cuda12] at the locked jax's
# version, in uv.lock beside torch's nvidia-* pins). `make bench-gpu` runs it first; a later
# `make setup` after a change of pyproject.toml or uv.lock takes the extra out again.
setup-gpu: $(STAMP)
	@$(INSTALL_UV)
	$(UV) sync --frozen --compile-bytecode --all-extras

# Part of it (uv sync removes what the chosen extras leave out, so the full stamp goes too):
# the core and the JAX side (train and evaluate on a precomputed feature store; no torch), or the
# core alone (the formats layer, the light client vfjax.client and the vf shell; no jax, no torch).
setup-jax:
	@$(INSTALL_UV)
	@rm -f $(STAMP)
	$(UV) sync --frozen --compile-bytecode --extra jax

setup-client:
	@$(INSTALL_UV)
	@rm -f $(STAMP)
	$(UV) sync --frozen --compile-bytecode

# Two passes: everything on two worker processes (pytest-xdist, whole modules per worker), then
# the tests marked `serial` one at a time, whose figures need the other core free. The second
# pass runs even when the first fails, and make fails if either did.
XDIST := -n 2 --dist loadfile
test: setup
	rc=0; $(BIN)/pytest -q -m "not long and not serial" $(XDIST) --durations=30 || rc=$$?; \
	$(BIN)/pytest -q -m "serial and not long" --durations=10 || { r=$$?; [ $$rc != 0 ] || rc=$$r; }; \
	exit $$rc

test-fast: setup
	$(BIN)/pytest -q -m "not slow and not long" $(XDIST)

# The long forms CI does not run (tests marked `long`: a whole experiment's miniature, the
# ten-minute server stress, the many-trial kills).
test-long: setup
	$(BIN)/pytest -q -m long

lint: setup
	$(BIN)/ruff check vfjax features experiments tests
	$(BIN)/ruff format --check vfjax features experiments tests

format: setup
	$(BIN)/ruff check --fix vfjax features experiments tests
	$(BIN)/ruff format vfjax features experiments tests

# The main job end to end on data the project makes itself; DEMO_ARGS="--encoder-weights DIR" for real
# DINOv3 weights (or set VF_DINOV3_WEIGHTS). An interrupted demo continues where it stopped.
DEMO_ARGS ?=
demo: setup
	$(BIN)/vf demo --out demo $(DEMO_ARGS)

# Each script prints its figures (ratios against a baseline in the same run); docs/benchmarks.md.
bench: setup
	$(BIN)/python experiments/bench_labels.py
	$(BIN)/python experiments/bench_extract.py
	$(BIN)/python experiments/bench_train.py --steps 4 --interleave 5
	$(BIN)/python experiments/profile_train.py --steps 4 --top 14 --torch
	$(BIN)/python experiments/bench_sweep.py --members 5 --steps 3
	$(BIN)/python experiments/bench_serve.py --ticks 20 --warmup 3 --sessions 1,2,4

# Every benchmark at the paper's shapes on one CUDA GPU (training step, 100 epochs of 181k
# windows, the sweep, the serving table's encoder paths with ViT-L/16 at 512 px, the serving tick
# under K sessions), unattended in under 10 minutes: a markdown table each in bench-gpu/
# (docs/benchmarks.md). Installs CUDA JAX first (setup-gpu). Without a CUDA GPU it refuses;
# `--toy` runs it at tiny shapes on the CPU.
bench-gpu: setup-gpu
	$(BIN)/python experiments/bench_gpu.py --out bench-gpu

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
