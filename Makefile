# lerobot-ragdiff — two commands for a newcomer: `make demo` (the main job) and `make test`.
PYTHON ?= python3.12
VENV   ?= .venv
BIN    := $(VENV)/bin
export HF_HUB_OFFLINE ?= 1
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: venv test demo bench clean

$(BIN)/.installed: pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	@touch $@

venv: $(BIN)/.installed

test: venv
	$(BIN)/python -m pytest -q tests

demo: venv
	$(BIN)/python -m lerobot_ragdiff.scripts.demo $(if $(TRAIN),--train=true,)

BUDGET ?= smoke
bench: venv
	$(BIN)/lerobot-ragdiff-bench --budget=$(BUDGET)

clean:
	rm -rf outputs .pytest_cache
