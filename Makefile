# Two commands do all the set-up on a fresh machine:
#   make demo   - create/reuse .venv, install, run the main job on the built-in data (synth, features, reconstruct)
#   make test   - create/reuse .venv, install, run the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install clean-venv

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test,ray]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dhoi-bench data synth
	$(VENV)/bin/dhoi-bench data features --root data/synth --subset test
	$(VENV)/bin/dhoi-bench reconstruct

test: $(STAMP)
	OMP_NUM_THREADS=2 $(PY) -m pytest -q

clean-venv:
	rm -rf $(VENV)
