# Set-up and entry points. `make demo` and `make test` are the README's two commands: each one
# creates the virtual environment from pyproject.toml's extras on first use.
SHELL := /bin/bash
# lerobot 0.6.1 needs Python 3.12 (pyenv's shim answers `python3.12` only when that version is selected).
PY312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { echo $$p; break; }; done)
PY311 ?= $(shell for p in python3.11 $$HOME/.pyenv/versions/3.11*/bin/python3.11 /usr/bin/python3.11; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null && { echo $$p; break; }; done)
VENV := .venv
CORE_VENV := .venv-core
PYTEST_ARGS ?=
# pytest-xdist workers: most tests step robosuite or a tiny model in one Python thread, so two
# workers use both cores of a 2-core CI machine (`make test PYTEST_WORKERS=0` runs in one process)
PYTEST_WORKERS ?= 2

.PHONY: setup demo test test-full test-core lint bench clean

$(VENV)/.installed: pyproject.toml lerobot_policy_deas/pyproject.toml
	@test -n "$(PY312)" || { echo "error: Python 3.12 not found (lerobot 0.6.1 needs it). Install it with"; \
		echo "  pyenv install 3.12 && pyenv local 3.12      (or on Debian/Ubuntu: sudo apt-get install python3.12 python3.12-venv)"; \
		echo "then rerun, or set PY312=/path/to/python3.12"; exit 2; }
	$(PY312) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[all]'
	$(VENV)/bin/pip install -q -e ./lerobot_policy_deas
	touch $@

# The core alone on Python 3.11 and the CPU torch wheel, without lerobot/robosuite/transformers.
$(CORE_VENV)/.installed: pyproject.toml
	@test -n "$(PY311)" || { echo "error: Python 3.11 not found; set PY311=/path/to/python3.11 (pyenv install 3.11)"; exit 2; }
	$(PY311) -m venv $(CORE_VENV)
	$(CORE_VENV)/bin/pip install -q --upgrade pip
	$(CORE_VENV)/bin/pip install -q 'torch==2.13.0'
	$(CORE_VENV)/bin/pip install -q -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

demo: $(VENV)/.installed
	MUJOCO_GL=egl $(VENV)/bin/deas-vla demo --quick

# CI (.ci/run sets DEAS_REQUIRE_CORE=1) always runs the core on Python 3.11 + CPU torch; a user's
# `make test` skips it with one line when Python 3.11 is missing, since the full suite does not need it.
test: test-full
ifneq ($(PY311),)
	$(MAKE) test-core
else ifeq ($(DEAS_REQUIRE_CORE),1)
	@echo "error: Python 3.11 not found, and CI requires the core run on it; set PY311=/path/to/python3.11"; exit 2
else
	@echo "make test: skipping the core run on Python 3.11 + CPU torch (no python3.11 here; CI runs it)"
endif

test-full: $(VENV)/.installed
	MUJOCO_GL=egl $(VENV)/bin/python -m pytest -q -n $(PYTEST_WORKERS) $(PYTEST_ARGS)

test-core: $(CORE_VENV)/.installed
	$(CORE_VENV)/bin/python -c "import sys, deas_vla; heavy = {'lerobot', 'robosuite', 'transformers', 'mujoco'} & set(sys.modules); assert not heavy, heavy"
	$(CORE_VENV)/bin/python -m pytest -q -n $(PYTEST_WORKERS) tests/test_hlgauss.py tests/test_critic.py tests/test_rewards_chunks.py tests/test_train.py \
		tests/test_objective.py tests/test_train_hardening.py tests/test_qc_trainer.py tests/test_cli.py $(PYTEST_ARGS)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

bench: $(VENV)/.installed
	$(VENV)/bin/python benchmarks/train_throughput.py

clean:
	rm -rf $(VENV) $(CORE_VENV) runs
