# The README's two commands: `make demo` and `make test`.
# GPU users can override the torch pins, e.g. `make demo TORCH_PIN="torch==2.5.1 torchvision==0.20.1"`.
# `make test` runs pytest on two xdist workers (PYTEST_ARGS); `make test PYTEST_ARGS=` runs it serially.
# The dev install includes the [ray] extra, so the executor tests run (tests/pipeline/test_executor.py).
PYTHON ?= python3
VENV ?= .venv
TORCH_PIN ?= torch==2.14.1 torchvision==0.29.1
PIP := $(VENV)/bin/pip
PY := $(VENV)/bin/python
DEMO_OUT ?= runs/demo
PYTEST_ARGS ?= -n 2 --dist worksteal
PACKAGES := scenes planning ingest costmaps synthetic baselines registration vlm eval pipeline

.PHONY: demo test venv install install-dev lint clean

$(VENV)/.created:
	$(PYTHON) -m venv $(VENV)
	touch $@

$(VENV)/.torch: $(VENV)/.created
	$(PIP) install -q $(TORCH_PIN)
	touch $@

$(VENV)/.installed: $(VENV)/.torch pyproject.toml
	$(PIP) install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.torch pyproject.toml
	$(PIP) install -q -e ".[dev,ray]"
	touch $@ $(VENV)/.installed

install: $(VENV)/.installed
install-dev: $(VENV)/.installed-dev

demo: $(VENV)/.installed
	$(VENV)/bin/udav demo --out $(DEMO_OUT)

test: $(VENV)/.installed-dev
	$(PY) -m pytest $(PYTEST_ARGS)

lint: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check $(PACKAGES) tests benchmarks
	$(VENV)/bin/mypy $(PACKAGES)

clean:
	rm -rf $(VENV) runs .pytest_cache
