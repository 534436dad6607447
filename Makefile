# The two commands a new user needs: `make demo` and `make test`. Both bootstrap first (idempotent:
# Debian packages, the project venv with torch 2.11.0, .ogd/env), so a fresh machine needs nothing else.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
ENV := source .ogd/env &&
DEMO_DIR ?= runs/demo
PAPER_DIR ?= runs/paper

.PHONY: all bootstrap build release test demo paper gpu-binary clean

all: build

bootstrap:
	@./scripts/bootstrap.sh

build: bootstrap
	@$(ENV) cargo build

release: bootstrap
	@$(ENV) cargo build --release

# Every test in the workspace. The end-to-end tests run the `ogd` binary, so it is built first.
# Tests run one per core, so each torch process (ogd, its ranks, the reference scripts) computes on one
# thread unless OMP_NUM_THREADS says otherwise: a thread per core in every process oversubscribes the
# cores (README.md has the timings).
test: bootstrap
	@$(ENV) cargo build -p ogd && OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1} cargo test --workspace

# The main job on the built-in synthetic default (grows with the pipeline; see README).
demo: release
	@$(ENV) ./scripts/demo.sh target/release/ogd $(DEMO_DIR)

# The paper's Table 2 in the synthetic world at a size that tells differences from noise (~26 min on 2 cores).
paper: release
	@$(ENV) ./scripts/paper-small.sh target/release/ogd $(PAPER_DIR)

# The binary for the GPU machine: no MPI (that machine has no MPI runtime), copied into .carry/ for
# the device tool's `carry` (docs/gpu.md).
gpu-binary: bootstrap
	@$(ENV) cargo build --release -p ogd --no-default-features --target-dir target/gpu
	@mkdir -p .carry && strip -o .carry/ogd target/gpu/release/ogd && ls -l .carry/ogd

clean:
	cargo clean
