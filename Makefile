# ovaf: two commands on a fresh Debian/Ubuntu machine: `make demo`, `make test`.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.ovaf-setup
TORCH   ?= torch==2.13.0
OUT     ?= out
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

# Run GUI-capable commands under Xvfb when there is no display.
XRUN := $(shell if [ -z "$$DISPLAY" ] && command -v xvfb-run >/dev/null 2>&1; then echo "xvfb-run -a -s '-screen 0 1600x1000x24'"; fi)

.PHONY: setup demo test bench screenshots clean

setup: $(STAMP)

$(STAMP): pyproject.toml packaging/constraints.txt packaging/apt-packages.txt
	bash packaging/install-system-deps.sh
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q "$(TORCH)"
	$(VPY) -m pip install -q -c packaging/constraints.txt -e ".[dev]"
	$(VPY) -m ovaf_app.native || echo "(continuing with the reference paths: torch, scipy)"
	touch $(STAMP)

demo: setup
	$(XRUN) $(VPY) app.py demo --out $(OUT)

# Tests run in a random order (pytest-randomly); the seed is printed so a failure can be replayed with
# `make test SEED=N`.
ifndef SEED
SEED := $(shell od -An -N2 -tu2 /dev/urandom | tr -d ' ')
endif

# TEST_JOBS pytest-xdist workers, whole test files to each (module fixtures built once); each has its own Xvfb
# screen (tests/conftest.py). TEST_JOBS=0 runs in this process.
TEST_JOBS ?= 2

test: setup
	@echo "test order: --randomly-seed=$(SEED) (replay: make test SEED=$(SEED))"
	$(XRUN) $(VPY) -m pytest -q -ra -p randomly --randomly-seed=$(SEED) -n $(TEST_JOBS) --dist loadfile

bench: setup
	$(VPY) app.py bench --json $(OUT)/bench.json

screenshots: setup
	$(XRUN) $(VPY) app.py demo --out $(OUT) --screenshots docs/images

clean:
	rm -rf $(OUT) .pytest_cache
