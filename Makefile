# Set-up is part of every target: a local virtual environment is created (or reused) on first use.
# An already installed torch is reused; otherwise torch==2.13.0 is installed: pinned exactly, so that pip
# takes the CPU build this workplace keeps on disk (an open range would pull a CUDA build of several GB;
# no other index is reachable here). The `gym` extra adds gymnasium with MuJoCo (robustreach.gym, tests).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test setup clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv --system-site-packages $(VENV)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,gym]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/robustreach reproduce pendulum --quick --out results/pendulum_quick

test: $(STAMP)
	$(PY) -m pytest

clean:
	rm -rf $(VENV) results
