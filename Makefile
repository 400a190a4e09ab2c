# Everything runs through uv with the committed lock file; `make setup` installs uv if missing.
UV ?= $(shell command -v uv 2>/dev/null || echo "$(HOME)/.local/bin/uv")
PYTHON_VERSION ?= 3.11

.PHONY: setup run print test bench bed reproduce-quick lint format clean

# Bytecode is compiled once here, so no process compiles its imports again (every service
# and command would, where PYTHONDONTWRITEBYTECODE is set); the kernels are built by uv.
setup:
	@command -v uv >/dev/null 2>&1 || test -x "$(UV)" || python3 -m pip install --quiet --user uv
	$(UV) sync --frozen --python $(PYTHON_VERSION)
	@$(UV) run --frozen python -m inkjet.bytecode common/src services

run: setup  ## the paper's T-shape job (60×60, 5 layers, N = 5, DMPC, open loop beside it) on a local cluster
	@mkdir -p results
	$(UV) run inkjet example-job > results/t-shape.yaml
	$(UV) run inkjet cluster up --workers 4
	@trap '$(UV) run inkjet cluster down' EXIT; \
	  job=$$($(UV) run inkjet submit results/t-shape.yaml) && \
	  $(UV) run inkjet result $$job --out results/t-shape

print: setup  ## the same job in this one process, no cluster
	$(UV) run inkjet print --out results/t-shape-local

test: setup
	$(UV) run pytest -q

bench: setup
	$(UV) run python benchmarks/bench_kernel.py
	$(UV) run python benchmarks/bench_runtime.py
	$(UV) run python benchmarks/bench_model.py
	$(UV) run python benchmarks/bench_controllers.py

bed: setup  ## a 1000 × 1000 bed (T-shape, N = 5, 10 × 10 regions) end to end on a local cluster of 2 workers
	$(UV) run python benchmarks/bench_bed.py --size 1000 --workers 2 --mode peer

reproduce-quick: setup
	$(UV) run inkjet reproduce --quick --out results/reproduction-quick

lint: setup  ## ruff's checks and formatting, and mypy ([tool.mypy] in pyproject.toml)
	$(UV) run ruff check .
	$(UV) run ruff format --check .
	$(UV) run mypy

format: setup
	$(UV) run ruff format .
	$(UV) run ruff check --fix .

clean:
	rm -rf results .pytest_cache .ruff_cache

# --- containers (docs/containers.md, docs/deploy.md) --------------------------------------------
.PHONY: images e2e stack swarm-test

images: setup  ## base image (mmdebstrap), wheelhouse and app image; reuses what is up to date
	PATH="$(dir $(UV)):$$PATH" bash docker/build-images.sh

e2e: setup  ## builds the images if needed, then the compose end-to-end tests
	$(UV) run pytest -q -m docker tests/test_compose_e2e.py

stack:  ## the Swarm stack on this manager: secrets from INKJET_CERTS_DIR (default .inkjet/certs), then deploy
	bash docker/stack.sh secrets
	bash docker/stack.sh deploy

swarm-test: setup  ## builds the images if needed, then the Swarm stack tests on a single-node swarm
	$(UV) run pytest -q -m swarm tests/test_swarm.py
