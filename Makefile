# The two commands of the README, and a few more.
#   make run    the main job: the full closed loop on the paper's example
#   make test   every test (unit, node, integration, colcon route)
#   make ns3    the packet plant's optional ns-3 (--model packet installs it on first use)
# Each target creates the virtual environment on first use.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PKGS   := src/aqm_common src/aqm_plant src/aqm_pid_controller src/aqm_tuner src/aqm_bringup
# ament_index_python finds the message packages through the venv prefix
export AMENT_PREFIX_PATH := $(abspath $(VENV))

.PHONY: run test bench venv ns3 colcon clean

$(STAMP): requirements.txt $(wildcard src/*/setup.py src/*/setup.cfg src/*/package.xml)
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || \
	  { echo "error: $(PYTHON) is not Python 3.11 (the ROS 2 Jazzy wheels are built for 3.11); run e.g. make PYTHON=python3.11 ..." >&2; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "installing ROS 2 Jazzy (rclpy, messages) and the Python dependencies into $(VENV) ..."
	$(PY) -m pip install -qq --progress-bar off -r requirements.txt
	$(PY) -m pip install -qq --no-deps $(foreach p,$(PKGS),-e $(p))
	@# the bytecode of the editable packages, as pip writes it for the installed ones: every
	@# node process would compile them from source where PYTHONDONTWRITEBYTECODE is set
	$(PY) -m compileall -q $(PKGS)
	@touch $(STAMP)

venv: $(STAMP)

# ns-3 3.44 (the ns3 Python bindings from PyPI, on cppyy) for `aqm_plant.model = packet`:
# a ~120 MB download and about 2 minutes on a fresh machine, so not part of the default set-up
ns3: $(STAMP)
	$(PY) -m aqm_plant.packet_ns3 install

# (ARGS="--model packet": ns-3 is installed first, outside the run's network namespace)
run: $(STAMP) $(if $(findstring packet,$(ARGS)),ns3)
	scripts/isolated $(VENV)/bin/aqm run $(ARGS)

test: $(STAMP)
	scripts/isolated $(PY) -m pytest $(PYTEST_ARGS)

# CI (CI=true) runs the packet plant's tests too, so there `make test` installs ns-3 first,
# outside the tests' private network namespace (elsewhere those tests skip without it)
ifeq ($(CI),true)
test: ns3
endif

bench: $(STAMP)
	scripts/isolated $(PY) bench/run_all.py

colcon: $(STAMP)
	. $(VENV)/bin/activate && colcon build --base-paths src --build-base build --install-base install

clean:
	rm -rf build install log results .pytest_cache
