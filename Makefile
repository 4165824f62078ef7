# The two commands of the README: `make demo` and `make test`. Both set up .venv from the lock file first.
PYTHON ?= python3.11
VENV   ?= .venv
STAMP  := $(VENV)/.installed

.PHONY: setup setup-blender demo test test-core test-blender extension bench lock clean

PIP    := $(VENV)/bin/python -m pip install --quiet --disable-pip-version-check

$(STAMP): requirements.lock requirements-oracle.lock tools/btf-extractor.lock tools/python-sane.lock pyproject.toml
	sh tools/install-system-packages.sh
	$(PYTHON) -m venv $(VENV)
	$(PIP) --require-hashes -r requirements.lock
	$(PIP) --require-hashes -r requirements-oracle.lock
	$(PIP) --require-hashes --no-deps --no-build-isolation --no-binary btf-extractor -r tools/btf-extractor.lock
	$(PIP) --require-hashes --no-deps --no-build-isolation --no-binary python-sane -r tools/python-sane.lock
	$(PIP) --no-deps --no-build-isolation -e .
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP) $(VENV)-blender50/.installed
	$(VENV)/bin/btf demo -o build/demo
	$(VENV)-blender50/bin/python scenes/run_flow.py --btf build/demo/leather/sample.btf --scans build/demo/leather \
		--fit preview -o build/demo/leather/blender

# The Blender side runs on the real bpy module from PyPI, once on the LTS and once on the latest
# release: .venv-blender42 (bpy 4.2.0) and .venv-blender50 (bpy 5.0.1), each with btf_core installed.
BLENDERS := 42 50
BLENDER_STAMPS := $(foreach b,$(BLENDERS),$(VENV)-blender$(b)/.installed)

$(VENV)-blender%/.installed: requirements-blender%.lock tools/python-sane.lock pyproject.toml
	sh tools/install-system-packages.sh
	$(PYTHON) -m venv $(VENV)-blender$*
	$(VENV)-blender$*/bin/python -m pip install --quiet --disable-pip-version-check --require-hashes -r requirements-blender$*.lock
	$(VENV)-blender$*/bin/python -m pip install --quiet --disable-pip-version-check --require-hashes --no-deps --no-build-isolation --no-binary python-sane -r tools/python-sane.lock
	$(VENV)-blender$*/bin/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $@

# Blender 5.1 and newer run Python 3.13 with numpy 2.3: a bpy 5.1 environment of its own, where the
# Blender 5.1 extension zip is installed and run (it brings its own btf_core and wheels).
PYTHON313 ?= $(shell sh tools/find-python.sh 3.13)
BLENDER51 := $(VENV)-blender51/.installed

$(BLENDER51): requirements-blender51.lock
	@test -n "$(PYTHON313)" || { echo "no Python 3.13 for the Blender 5.1 tests (see tools/find-python.sh)"; exit 1; }
	$(PYTHON313) -m venv $(VENV)-blender51
	$(VENV)-blender51/bin/python -m pip install --quiet --disable-pip-version-check --require-hashes -r requirements-blender51.lock
	touch $@

setup-blender: $(BLENDER_STAMPS) $(BLENDER51)

test: $(STAMP) $(BLENDER_STAMPS) $(BLENDER51)
	$(VENV)/bin/python -m pytest -q --doctest-modules btf_core tests --ignore=tests/blender
	for b in $(BLENDERS); do $(VENV)-blender$$b/bin/python -m pytest -q tests/blender || exit 1; done
	$(VENV)-blender51/bin/python -m pytest -q --confcutdir=tests/blender tests/blender/test_extension.py

# The Blender extension: one zip per platform and Blender range in dist/, validated by Blender's own tool.
extension: $(VENV)-blender50/.installed
	$(VENV)-blender50/bin/python tools/build_extension.py -o dist

test-core: $(STAMP)
	$(VENV)/bin/python -m pytest -q --doctest-modules btf_core tests --ignore=tests/blender

test-blender: $(BLENDER_STAMPS) $(BLENDER51)
	for b in $(BLENDERS); do $(VENV)-blender$$b/bin/python -m pytest -q tests/blender || exit 1; done
	$(VENV)-blender51/bin/python -m pytest -q --confcutdir=tests/blender tests/blender/test_extension.py

bench: $(STAMP)
	$(VENV)/bin/python bench/run_all.py

# Regenerate the lock file after changing requirements.in (needs the network).
lock:
	$(PYTHON) -m venv build/lockenv
	build/lockenv/bin/pip install --quiet pip-tools==7.4.1
	build/lockenv/bin/pip-compile --quiet --generate-hashes --strip-extras --allow-unsafe --no-emit-find-links -o requirements.lock requirements.in
	build/lockenv/bin/pip-compile --quiet --generate-hashes --strip-extras --allow-unsafe --no-emit-find-links -o requirements-oracle.lock requirements-oracle.in
	for b in $(BLENDERS); do build/lockenv/bin/pip-compile --quiet --generate-hashes --strip-extras --allow-unsafe --no-emit-find-links -o requirements-blender$$b.lock requirements-blender$$b.in; done
	$(PYTHON313) -m venv build/lockenv313
	build/lockenv313/bin/pip install --quiet pip-tools==7.4.1
	build/lockenv313/bin/pip-compile --quiet --generate-hashes --strip-extras --allow-unsafe --no-emit-find-links -o requirements-blender51.lock requirements-blender51.in

clean:
	rm -rf $(VENV) $(VENV)-blender* build
