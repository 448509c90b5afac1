# tclfleet — the two commands: `make demo` (main job) and `make test` (whole suite).
# Both create .venv and install everything they need (pip; apt-get for the AVR toolchain, nftables, chromium, mosquitto).
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
APT_PKGS := gcc-avr avr-libc binutils-avr arduino-core-avr simavr libsimavr-dev nftables iproute2 chromium mosquitto
export PLATFORMIO_SETTING_ENABLE_TELEMETRY := no

.PHONY: demo test venv sysdeps lint bench reproduce clean bytecode

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[all,test]'   # every extra but [peers] (docs/install.md)
	touch $(STAMP)

venv: $(STAMP)

# The project's bytecode, compiled once: with PYTHONDONTWRITEBYTECODE set (as on these machines) no process writes
# it, so every agent worker, coordinator and CLI process the demo or the suite starts would compile the sources
# again (~0.1 s of CPU each). compileall writes it whatever that variable says, and skips what is up to date.
bytecode: $(STAMP)
	@$(BIN)/python -m compileall -q -j 0 tclbase edge_agent coordinator tclfleet >/dev/null

# System packages (Debian; skipped when present): the firmware build and emulator, nftables for the emulated hosts,
# chromium for the dashboard's browser test, mosquitto for the MQTT gateway's broker tests.
sysdeps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $$missing; \
	fi

# The main job: a real fleet of 300 agents over Zenoh (random -> synchronised -> desynchronised), watched live
# at the printed dashboard URL,
# judged and reported in runs/fleet_demo/report.md; the same fleet size following PJM RegD
# (runs/fleet_regulation/report.md); then the paper reproduction in runs/reproduce/.
demo: $(STAMP) bytecode
	$(BIN)/tclfleet fleet run tclfleet/scenarios/fleet_demo.toml -o runs/fleet_demo --overwrite --dashboard
	$(BIN)/tclfleet fleet run tclfleet/scenarios/fleet_regulation.toml -o runs/fleet_regulation --overwrite
	$(BIN)/tclfleet reproduce -o runs/reproduce

# Two lanes (pytest-xdist): tests that must not run side by side, or share an expensive fixture, keep to one lane
# (tests/conftest.py, lane_group). Three lanes finish in ~12 min instead of ~16 but starve the live-fleet tests of
# CPU: 2 of 4 runs here failed a timing-bound assertion (tests/README.md). `make test LANES=0` runs it in one process.
LANES ?= 2
test: $(STAMP) sysdeps bytecode
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -ra --durations=25 -n $(LANES) --dist loadgroup

# The fast lane (tests/README.md): no sockets, Zenoh, root, browser, AVR toolchain, nor anything over ~10 s;
# under a minute on 2 cores. `make test` still runs every test.
.PHONY: test-fast
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not (net or root or browser or avr or slow)"

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_simulator.py
	$(BIN)/python benchmarks/bench_peers.py
	$(BIN)/python benchmarks/bench_fleet.py

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf runs .pytest_cache
