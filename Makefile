# Two commands on a fresh machine: `make run` (the main job) and `make test`.
# Both create .venv and install torch==2.13.0 first, then the project: `make run` only its core
# dependencies (what serving needs), `make test` (and `make install`) also the extras the checks
# use (dev, postgres, bench, tensorboard, ray, docs). From a stock PyPI index on Linux that pin
# is the multi-GB CUDA build; pip takes the CPU build only where one is on hand (a local wheel
# directory, say). For the CPU build, install it first from PyTorch's CPU index (make then finds
# the pin satisfied):
#   python3 -m venv .venv && .venv/bin/pip install torch==2.13.0 \
#       --index-url https://download.pytorch.org/whl/cpu
VENV ?= .venv
PY := $(VENV)/bin/python
# CORE: the project and its core dependencies; STAMP: that plus the extras of the checks.
CORE := $(VENV)/.installed-core
STAMP := $(VENV)/.installed
EXTRAS := dev,postgres,bench,tensorboard,ray,docs

.PHONY: install run test lint docs chromium firefox postgresql llm-server clean

$(CORE): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e .
	touch $(CORE)

$(STAMP): $(CORE)
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP)

install: $(STAMP)

# Serving needs only the core dependencies (Ray jobs, PostgreSQL and TensorBoard are extras:
# `.venv/bin/pip install -e ".[ray]"` and so on; `make install` puts in all the checks' extras).
run: $(CORE)
	$(VENV)/bin/hybrid-agent serve

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy hybrid_agent api
	$(VENV)/bin/lint-imports --no-cache --no-logo

# The documentation site (mkdocs.yml, docs/), built strictly: a broken link or anchor, or a page
# missing from the nav, fails it. Output in site/ (git-ignored); `mkdocs serve` previews it.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet --site-dir site

# The HTML-report and console tests render in headless Chromium (Debian's package): installed
# when missing and we are root; otherwise nothing (those tests skip, saying how to install it).
chromium:
	@command -v chromium >/dev/null 2>&1 || [ "$$(id -u)" != 0 ] || { apt-get update -q && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; }

# The console's Firefox tests drive Debian's firefox-esr over Marionette (no geckodriver).
# Installed when missing and we are root; otherwise nothing (those tests skip, saying how).
firefox:
	@command -v firefox-esr >/dev/null 2>&1 || command -v firefox >/dev/null 2>&1 || \
	  [ "$$(id -u)" != 0 ] || { apt-get update -q && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q firefox-esr; }

# The store, API and jobs tests run on SQLite and on PostgreSQL: they start a throwaway cluster
# with Debian's server binaries (/usr/lib/postgresql/*/bin). Installed when missing and we are
# root; otherwise nothing (the PostgreSQL runs skip, saying how to install it).
postgresql:
	@ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || command -v initdb >/dev/null 2>&1 || \
	  [ "$$(id -u)" != 0 ] || { apt-get update -q && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql; }

# The LLM planner's tests against a real server use llama-cpp-python's (the `llm-server` extra).
# It compiles llama.cpp on first install (~7-12 min on 2 cores; pip caches the wheel). Where it
# can't be built, those tests skip, saying how to install it.
llm-server: $(STAMP)
	@$(PY) -c "import llama_cpp.server.app, gguf" 2>/dev/null || \
	  $(PY) -m pip install -q -e ".[llm-server]" || \
	  echo "llm-server: llama-cpp-python did not install; tests/test_llm_server.py will skip"

test: lint docs chromium firefox postgresql llm-server
	$(VENV)/bin/pytest

clean:
	rm -rf $(VENV) data runs site
