# Each target sets up its own virtual environment in .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# The CPU wheel on this machine's disk; a bare "torch" would pull a multi-GB CUDA build.
TORCH := torch==2.13.0

.PHONY: demo test docs site bench-knn clean

# torch first, then the package, so that pip never resolves torch on its own.
$(VENV)/.base: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip setuptools wheel
	$(PIP) install --quiet $(TORCH)
	$(PIP) install --quiet -e '.[viz]'
	touch $@

# torch-cluster has no wheel on PyPI: it compiles against the installed torch
# (about 12 minutes on 2 cores once; pip caches the built wheel).
$(VENV)/.test: $(VENV)/.base
	$(PIP) install --quiet --no-build-isolation -e '.[viz,test,cluster]'
	touch $@

demo: $(VENV)/.base
	$(PY) -m rpca_torch.demo --output-dir out/demo

test: $(VENV)/.test
	$(PY) -m ruff check rpca_torch tests benchmarks
	$(PY) -m ruff format --check rpca_torch tests benchmarks
	$(PY) -m pytest

# Every generated doc, from scratch (hours on 2 cores: quality.py alone about 95 min). The peers
# come with the bench extra; PCL, where used, is Debian's python3-pcl in /usr/bin/python3.
DOC_SCRIPTS := train quality edges gallery speed choices knn_backends normals outliers adaptive_k tiles
docs: $(VENV)/.test
	$(PIP) install --quiet -e '.[viz,test,cluster,bench]'
	for script in $(DOC_SCRIPTS); do $(PY) benchmarks/$$script.py || exit 1; done
	$(PY) -m mkdocs build --strict

# The documentation site alone (site/): the pages as they are and the API reference from the docstrings.
site: $(VENV)/.test
	$(PY) -m mkdocs build --strict

bench-knn: $(VENV)/.test
	$(PY) benchmarks/knn_backends.py

clean:
	rm -rf $(VENV) out site
