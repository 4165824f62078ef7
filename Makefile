# The two commands of the README: `make demo` and `make test`. Both set up .venv from the lock file first.
PYTHON ?= python3.11
VENV   ?= .venv
STAMP  := $(VENV)/.installed

.PHONY: setup demo test bench lock clean

PIP    := $(VENV)/bin/python -m pip install --quiet --disable-pip-version-check

$(STAMP): requirements.lock requirements-oracle.lock tools/btf-extractor.lock pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) --require-hashes -r requirements.lock
	$(PIP) --require-hashes -r requirements-oracle.lock
	$(PIP) --require-hashes --no-deps --no-build-isolation --no-binary btf-extractor -r tools/btf-extractor.lock
	$(PIP) --no-deps --no-build-isolation -e .
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/btf demo -o build/demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q --doctest-modules btf_core tests

bench: $(STAMP)
	$(VENV)/bin/python bench/run_all.py

# Regenerate the lock file after changing requirements.in (needs the network).
lock:
	$(PYTHON) -m venv build/lockenv
	build/lockenv/bin/pip install --quiet pip-tools==7.4.1
	build/lockenv/bin/pip-compile --quiet --generate-hashes --strip-extras --allow-unsafe --no-emit-find-links -o requirements.lock requirements.in
	build/lockenv/bin/pip-compile --quiet --generate-hashes --strip-extras --allow-unsafe --no-emit-find-links -o requirements-oracle.lock requirements-oracle.in

clean:
	rm -rf $(VENV) build
