# Two commands do all set-up: `make demo` and `make test` create .venv and install on first use.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Debian packages the stack needs at run time (installed when missing and we are root)
APT_PKGS := libusb-1.0-0 libgl1 libegl1 libgomp1
OUT    ?= out

.PHONY: demo test lint bench clean system arch

system:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else echo "please install:$$missing (sudo apt-get install$$missing)"; exit 1; fi; fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (pybullet ships wheels up to CPython 3.11)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[sim,train,cluster,realsense,dev]"
	# the Orbbec SDK without its declared deps: it pins open3d==0.18 and numpy<2 for its examples only
	$(BIN)/pip install -q --no-deps pyorbbecsdk2==2.1.2
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/vbm-run --planner vbm --episodes 5 --seed 0 --record $(OUT)/demo.mcap --json $(OUT)/demo.json --plot $(OUT)/demo.png

test: $(STAMP)
	$(BIN)/python -m pytest

arch: $(STAMP)
	$(BIN)/python tests/test_architecture.py

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/vbm-eval baselines --scenes 100 --seed 0 --json $(OUT)/baselines.json --plot $(OUT)/baselines.png
	$(BIN)/vbm-eval oracle --scenes 50 --seed 1000 --json $(OUT)/oracle.json
	$(BIN)/python -m vbm.sim.bench.cameras --frames 50 --repeats 3 --json $(OUT)/bench_cameras.json
	$(BIN)/python -m vbm.sim.bench.table --out $(OUT)/bench   # Table I, the scene families, camera maps, time

clean:
	rm -rf $(VENV) $(OUT) *.egg-info
