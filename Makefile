# h2df: one command to set up (make setup), one to run the main job (make demo),
# one for the test suite (make test). Everything installs into .venv and ros_ws/install.
#
# With ROS 2 Jazzy from apt already installed:  make setup ROS_UNDERLAY=/opt/ros/jazzy

SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
ROS_UNDERLAY ?=
PYTEST_ARGS ?=

VENV_STAMP := $(VENV)/.h2df-installed
BUILD_STAMP := ros_ws/install/.h2df-built
# What a rebuild needs: package manifests, messages, launch/config files; not the Python modules
# (the symlink install links them), so editing a module costs no rebuild.
WORKSPACE_SOURCES := $(shell find ros_ws/src -type f -not -path 'ros_ws/src/*/h2df_*/*' -not -name '*.pyc' 2>/dev/null)

.PHONY: setup demo test bench plant-model policies fallback-map clean help

help:
	@echo "make setup  - create .venv, install pinned dependencies, build ros_ws (idempotent)"
	@echo "make demo   - set up if needed, then run the main end-to-end job (DEMO_QUICK=1: a few hundred cycles a step)"
	@echo "make test   - set up if needed, then run the whole test suite"
	@echo "make bench  - measure every figure (bench/run_all.py) and compare the controllers on both plants (about 6 min);"
	@echo "              keep the run in docs/bench/ and docs/comparison/ and rewrite the README's results"
	@echo "make plant-model - re-fit the shipped GRU plant on Test_502 (about 10 minutes) and ship it"
	@echo "make policies - re-train the shipped PPO and TD3 policies on the shipped plant (about 15 minutes) and ship them"
	@echo "make fallback-map - re-fit the shipped fallback map on Test_502 against the shipped plant (seconds) and ship it"
	@echo "make clean  - remove .venv and the workspace build"

setup: $(BUILD_STAMP)

$(VENV_STAMP): requirements/base.txt requirements/ros.txt training/pyproject.toml scripts/fix_ros_cmake_paths.py
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "h2df needs Python 3.11 (the ROS 2 Jazzy wheels are cp311); set PYTHON=/path/to/python3.11"'
	@if [ -n "$(ROS_UNDERLAY)" ]; then \
	    test -f "$(ROS_UNDERLAY)/setup.bash" || { echo "ROS_UNDERLAY=$(ROS_UNDERLAY) has no setup.bash"; exit 1; }; \
	    test -x $(VENV)/bin/python || $(PYTHON) -m venv --system-site-packages $(VENV); \
	    echo "$(ROS_UNDERLAY)" > $(VENV)/h2df-ros-underlay; \
	else \
	    test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV); \
	    rm -f $(VENV)/h2df-ros-underlay; \
	fi
	$(VENV)/bin/python -m pip install --quiet --upgrade pip==24.3.1
	$(VENV)/bin/python -m pip install --quiet -r requirements/base.txt
	@if [ -z "$(ROS_UNDERLAY)" ]; then \
	    echo "$(VENV)/bin/python -m pip install -r requirements/ros.txt"; \
	    $(VENV)/bin/python -m pip install --quiet -r requirements/ros.txt && \
	    $(VENV)/bin/python scripts/fix_ros_cmake_paths.py $(VENV); \
	fi
	$(VENV)/bin/python -m pip install --quiet --no-deps --no-build-isolation -e training
	touch $@

$(BUILD_STAMP): $(VENV_STAMP) $(WORKSPACE_SOURCES)
	scripts/build_workspace.sh
	touch $@

demo: setup
	source env.sh && scripts/demo.sh

test: setup
	source env.sh && scripts/run_tests.sh $(PYTEST_ARGS)

SHIPPED_PLANT := ros_ws/src/h2df_plant/h2df_plant/data/plant_test502

# bench/results.{json,md} are the latest run's (not committed); docs/bench/ and docs/comparison/ keep the full
# run's, and the README's results are written from them.
bench: setup
	source env.sh && run=runs/bench-$$(date +%Y%m%d-%H%M%S) && \
	python bench/run_all.py && \
	h2df agent compare --plant $(SHIPPED_PLANT) --reference generated --out $$run/compare-gru && \
	h2df agent compare --plant virtual --reference generated --out $$run/compare-virtual && \
	mkdir -p docs/bench docs/comparison/gru docs/comparison/virtual && \
	cp bench/results.json bench/results.md docs/bench/ && \
	for plant in gru virtual; do \
	    cp $$run/compare-$$plant/comparison.json $$run/compare-$$plant/comparison.md \
	       $$run/compare-$$plant/comparison_imep.png $$run/compare-$$plant/comparison_limits.png docs/comparison/$$plant/; \
	done && \
	python bench/readme_results.py && echo "kept the run in docs/bench/ and docs/comparison/ (runs: $$run)"

plant-model: setup
	source env.sh && run=runs/plant-model-$$(date +%Y%m%d-%H%M%S) && \
	h2df data import "$$H2DF_DATA_DIR/Test_502_NoPress.mat" --out $$run/test502_bag && \
	h2df plant fit --data $$run/test502_bag --out $$run/fit && \
	rm -rf $(SHIPPED_PLANT) && cp -r $$run/fit/plant $(SHIPPED_PLANT) && \
	cp $$run/fit/metrics.json $$run/fit/*.png docs/plant_test502/ && \
	echo "shipped $$run/fit/plant as $(SHIPPED_PLANT)"

SHIPPED_FALLBACK_MAP := ros_ws/src/h2df_agent/h2df_agent/data/fallback_map
SHIPPED_POLICIES := ros_ws/src/h2df_agent/h2df_agent/data/policies
policies: setup
	source env.sh && run=runs/policies-$$(date +%Y%m%d-%H%M%S) && \
	h2df agent train --algo ppo --seed 0 --time-limit 840 --out $$run/ppo && \
	h2df agent train --algo td3 --seed 0 --time-limit 840 --out $$run/td3 && \
	for algo in ppo td3; do \
	    rm -rf $(SHIPPED_POLICIES)/$$algo && cp -r $$run/$$algo/policy $(SHIPPED_POLICIES)/$$algo && \
	    cp $$run/$$algo/learning_curve.* $$run/$$algo/metrics.json $$run/$$algo/config.json docs/policies/$$algo/; \
	done && echo "shipped the policies of $$run"

fallback-map: setup
	source env.sh && run=runs/fallback-map-$$(date +%Y%m%d-%H%M%S) && \
	h2df agent fit-fallback --data "$$H2DF_DATA_DIR/Test_502_NoPress.mat" --out $$run && \
	rm -rf $(SHIPPED_FALLBACK_MAP) && cp -r $$run/fallback_map $(SHIPPED_FALLBACK_MAP) && \
	cp $$run/fallback_map.png docs/fallback_map.png && echo "shipped the fallback map of $$run"

clean:
	rm -rf $(VENV) ros_ws/build ros_ws/install ros_ws/log
