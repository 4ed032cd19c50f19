# Two-command quick start: `make demo` and `make test` set everything up themselves.
VENV    ?= .venv
PYTHON  ?= python3
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
DEMO_OUT ?= demo_out
# The CPU build of torch; a bare `torch` would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup demo test bench clean system-deps

setup: $(STAMP)

# open3d links libusb-1.0 even in its CPU wheel; install Debian's package when it is missing.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing Debian package libusb-1.0-0 (needed by open3d)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || \
	  { $$SUDO apt-get update -q >/dev/null && $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null; } || \
	  { echo "could not install libusb-1.0-0; install it with your package manager" >&2; exit 1; }; \
	fi

$(STAMP): pyproject.toml | system-deps
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# Simulate a 3-robot world (an unseen seed), then replay it as a fleet: one map server and
# three agents over Zenoh on loopback, from scans alone, with the shipped PinNet weights and
# compact keyframes; prints merged / loops / ATE / bytes.
demo: $(STAMP)
	$(VENV)/bin/pinnet demo --out $(DEMO_OUT)/world
	$(VENV)/bin/pinnet-replay --sequences $(DEMO_OUT)/world/robot0 $(DEMO_OUT)/world/robot1 \
	  $(DEMO_OUT)/world/robot2 --describer pinnet --out $(DEMO_OUT)/replay --evaluate

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/simulator_speed.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) *.egg-info
