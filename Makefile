# Developer entry points. `make demo` and `make test` are the README's two commands.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.openflame-setup
PYTEST_ARGS ?=

.PHONY: docs setup demo test test-quick test-ts deploy-test lint bench bench-dns bench-registry bench-client bench-ts bench-web bench-capture bench-update bench-node bench-node-admission bench-node-federation bench-federation eval-client vectors schema web pages clean

setup: $(STAMP)

$(STAMP): deploy/dev-setup.sh constraints.txt requirements-dev.txt client-sdk/pyproject.toml deploy/server/pyproject.toml \
          registry/pyproject.toml dns/pyproject.toml vps-node/pyproject.toml deploy/testbed/pyproject.toml \
          package-lock.json
	VENV=$(VENV) bash deploy/dev-setup.sh
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/openflame demo

test: setup
	$(PY) -m tests.run_groups $(PYTEST_ARGS)

# The suite without the tests marked slow (map builds, browsers, federations, compose, fuzzing,
# NSD/Knot comparisons: tests/conftest.py's SLOW_*), for a quick check while working. CI runs `make test`.
test-quick: setup
	$(PY) -m tests.run_groups -m "not slow" $(PYTEST_ARGS)

# The TypeScript SDK's suite alone (make test runs it too, through tests/client/test_ts_sdk.py).
test-ts: setup
	cd client-sdk/ts && npm test

# The compose stack end to end (Docker Engine and Compose: deploy/docker-setup.sh).
deploy-test: setup
	VENV=$(VENV) PYTEST_ARGS="$(PYTEST_ARGS)" bash deploy/stack-test.sh

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) bench/protocol_bench.py

bench-node: setup
	$(PY) bench/node_bench.py

bench-update: setup
	$(PY) bench/update_bench.py

bench-federation: setup
	$(PY) bench/federation_bench.py

bench-node-admission: setup
	$(PY) bench/node_admission_bench.py

bench-node-federation: setup
	$(PY) bench/node_federation_bench.py

bench-registry: setup
	$(PY) bench/registry_bench.py

bench-dns: setup
	$(PY) bench/dns_bench.py

bench-client: setup
	$(PY) bench/client_bench.py

bench-ts: setup
	$(PY) bench/ts_bench.py

bench-web: setup
	$(PY) bench/web_bench.py

# Importing a 2-minute 60 fps phone capture (Stray Scanner, generated), and half of it.
bench-capture: setup
	$(PY) bench/capture_bench.py

web: setup
	$(VENV)/bin/openflame web

# Every page (npm workspaces, root package.json): the node's and the explorer into their parts'
# package data (vps-node/src/openflame/node/pages, registry/src/openflame/registry/pages), the SDK's
# examples (AR verifier, benchmark viewer) into client-sdk/ts/dist/web. `make setup` runs it too.
pages: setup
	npm run --silent build

eval-client: setup
	$(VENV)/bin/openflame eval stitching --out out/eval
	$(VENV)/bin/openflame eval selector --out out/eval

vectors: setup
	$(PY) tests/vectors/generate.py

docs: setup
	$(PY) -m openflame.testbed.docgen

schema: setup
	$(VENV)/bin/openflame manifest schema > client-sdk/src/openflame/protocol/schemas/manifest-envelope.schema.json

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
