# lerobot-ragdiff — two commands for a newcomer: `make demo` (the main job) and `make test`.
PYTHON ?= python3.12
VENV   ?= .venv
BIN    := $(VENV)/bin
export HF_HUB_OFFLINE ?= 1
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: venv test demo bench clean

# The versions that computed the docs' figures; `make venv CONSTRAINTS=` takes the newest pyproject.toml allows.
CONSTRAINTS ?= constraints.txt

$(BIN)/.installed: pyproject.toml $(CONSTRAINTS)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]" $(if $(CONSTRAINTS),-c $(CONSTRAINTS),)
	@touch $@

venv: $(BIN)/.installed

# Most of the suite's time is single-threaded (LeRobot's import in each CLI the tests launch), so two
# workers use both cores; whole files stay on one worker, so a module's trained checkpoint is made once.
TEST_WORKERS ?= 2
test: venv
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

demo: venv
	$(BIN)/python -m lerobot_ragdiff.scripts.demo $(if $(TRAIN),--train=true,)

BUDGET ?= smoke
bench: venv
	$(BIN)/lerobot-ragdiff-bench --budget=$(BUDGET)

clean:
	rm -rf outputs .pytest_cache
