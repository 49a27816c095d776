# The README's two commands are `make demo` and `make test`; both start from an idempotent `make setup`.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(abspath $(VENV))/bin/python
STAMP := $(VENV)/.requirements-installed
# Keep all DDS traffic on this machine; logs out of $HOME.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_LOG_DIR ?= $(CURDIR)/log/ros

.PHONY: setup build test demo clean
setup: $(STAMP) build

$(STAMP): requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	touch $(VENV)/COLCON_IGNORE
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	touch $@

build: $(STAMP)
	$(VENV)/bin/colcon --log-base log build --base-paths . --build-base build --install-base install \
		--event-handlers console_direct- --packages-select roll_forecaster >/dev/null
	@echo "built into install/ (ros2 run resolves install/roll_forecaster/lib/roll_forecaster/<tool>)"

test: setup
	$(PY) -m pytest test

# The main job: regenerate the paper's three sea-state-7 datasets and bags with their validation
# table and figures, then replay a shipped bag through the installed node and score it live.
demo: setup
	$(PY) -m roll_forecaster.simulate --preset paper --out out/demo/datasets --figures out/demo/figures \
		--validate --spread-seeds 0 --report out/demo/simulator_validation.md
	$(PY) -m roll_forecaster.demo --rate 2 --out out/demo

clean:
	rm -rf build install log
