# hipjax: `make install`, `make test`, `make test-slow`, `make train ENV=walker_run_v1 [OBS=pixels] [SWEEP="hipbmdp.alpha_psi=0,0.1"]`,
# `make bench ENV=walker_run_v1`
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
ENV ?= walker_run_v1
ALGO ?= sac
STEPS ?=
SEEDS ?=
OUT ?=
OBS ?=
SWEEP ?=
DEVICES ?=
export MUJOCO_GL ?= egl

TRAIN_ARGS := --env $(ENV) --algo $(ALGO) $(if $(STEPS),--steps $(STEPS)) $(if $(SEEDS),--seeds $(SEEDS)) $(if $(OUT),--out $(OUT)) $(if $(OBS),--obs $(OBS)) $(if $(SWEEP),--sweep "$(SWEEP)") $(if $(DEVICES),--devices $(DEVICES))

.PHONY: install test test-slow train bench lint video render-check

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

# The editable install sees code changes; it is redone only when pyproject.toml (the pins) changes.
INSTALLED := $(VENV)/.installed

$(INSTALLED): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e ".[test,bench]"
	touch $@

install: $(INSTALLED)

# The default tier; `test-slow` runs the tests marked slow (whole programs compiled end to end),
# and CI (.ci/run) runs both.
test: $(INSTALLED)
	$(PY) -m pytest

test-slow: $(INSTALLED)
	$(PY) -m pytest -m slow

train: $(INSTALLED)
	$(PY) -m hipjax train $(TRAIN_ARGS)

# Brax's SAC reads raw observations: for ALGO=sac the bench compares equal work, without our encoder φ.
BENCH_ARGS ?= $(if $(filter sac,$(ALGO)),--sac.encoder none)

bench: $(INSTALLED)
	$(PY) -m hipjax bench --env $(ENV) --algo $(ALGO) $(BENCH_ARGS)

lint: $(INSTALLED)
	$(PY) -m ruff check hipjax envs tests experiments

# A video of RUN's policy, one panel per member: make video RUN=runs/x [VIDEO_ARGS="--member H"]
video: $(INSTALLED)
	$(PY) -m hipjax video $(RUN) $(VIDEO_ARGS)

# docs/rendering.md's table and images: hipjax's frames against mujoco.Renderer on every family
render-check: $(INSTALLED)
	$(PY) experiments/render_check.py
