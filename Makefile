# The two commands of the README: `make demo` and `make test`. Both create .venv themselves.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
export MPLBACKEND ?= Agg

.PHONY: setup demo test bench docs clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

demo: setup
	mkdir -p out
	$(BIN)/jaxctcr map cart-pendulum --tau1 0:0.18:181 --tau2 0:0.17:171 \
		--out out/cart_pendulum.h5 --plot out/cart_pendulum.png --overwrite

# The suite runs on TEST_WORKERS processes (pytest-xdist; a test file stays on one worker so its
# module fixtures are built once). TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= auto

test: setup
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# The site, into docs/_build/html: warnings are errors (broken cross-references, malformed pages,
# a failing notebook cell), then every internal link is checked. The notebooks run on the reduced
# grids (JAXCTCR_NOTEBOOK_SMALL=1; `make docs JAXCTCR_NOTEBOOK_SMALL=0` for the full ones) through a
# cache in docs/_build: a notebook whose code did not change is not executed again. A docstring that
# is not valid reStructuredText is shown as plain text; SPHINXFLAGS="-W -n -D jaxctcr_plain_docstrings=0"
# renders every docstring as reStructuredText, to see what those need.
DOCS_STAMP := $(VENV)/.docs-installed
SPHINXFLAGS ?= -W --keep-going -n

$(DOCS_STAMP): $(STAMP) pyproject.toml constraints.txt
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev,docs]'
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(BIN)/python -m sphinx $(SPHINXFLAGS) -b html docs docs/_build/html
	$(BIN)/python docs/check_links.py docs/_build/html

bench: setup
	$(BIN)/python benchmarks/rightmost_map.py

clean:
	rm -rf $(VENV) out *.egg-info docs/_build docs/api docs/notebooks
