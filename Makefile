# The README's two commands are `make demo` and `make test`; both start from an idempotent `make setup`.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(abspath $(VENV))/bin/python
STAMP := $(VENV)/.requirements-installed
# Keep all DDS traffic on this machine; logs out of $HOME.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_LOG_DIR ?= $(CURDIR)/log/ros

# The suite runs on two pytest-xdist workers (one per core here), a test file per worker at a time
# (its module fixtures are made once); conftest.py gives every test a ROS domain of its own.
WORKERS ?= 2
PYTEST := $(PY) -m pytest -p no:cacheprovider -n $(WORKERS) --dist loadfile

.PHONY: setup build test check demo clean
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
	$(PYTEST) --durations=15 test

# The inner loop: the lint, the import contracts and the fast unit tests of the ROS-free rooms.
check: setup
	$(PYTEST) --durations=5 test/package/test_flake8.py test/package/test_pep257.py \
		test/package/test_architecture.py test/data test/forecast test/sim/test_waves.py

# The main job: regenerate the paper's three sea-state-7 datasets and bags with their validation
# table and figures, then replay a shipped bag through the installed node and score it live.
demo: setup
	$(PY) -m roll_forecaster.simulate --preset paper --out out/demo/datasets --figures out/demo/figures \
		--validate --spread-seeds 0 --report out/demo/simulator_validation.md
	$(PY) -m roll_forecaster.demo --rate 2 --out out/demo

clean:
	rm -rf build install log
