# Developer entry points. `make demo` and `make test` are the README's two commands.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.openflame-setup
PYTEST_ARGS ?=

.PHONY: setup demo test lint bench vectors schema clean

setup: $(STAMP)

$(STAMP): deploy/dev-setup.sh constraints.txt requirements-dev.txt client-sdk/pyproject.toml \
          registry/pyproject.toml dns/pyproject.toml vps-node/pyproject.toml
	VENV=$(VENV) bash deploy/dev-setup.sh
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/openflame demo

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) bench/protocol_bench.py

vectors: setup
	$(PY) tests/vectors/generate.py

schema: setup
	$(VENV)/bin/openflame manifest schema > client-sdk/src/openflame/protocol/schemas/manifest-envelope.schema.json

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
