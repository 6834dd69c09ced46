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

.PHONY: setup demo test bench plant-model policies sample-efficiency fallback-map clean help

help:
	@echo "make setup  - create .venv, install pinned dependencies, build ros_ws (idempotent)"
	@echo "make demo   - set up if needed, then run the main end-to-end job (DEMO_QUICK=1: a few hundred cycles a step)"
	@echo "make test   - set up if needed, then run the whole test suite"
	@echo "make bench  - measure every figure (bench/run_all.py) and compare the controllers on both plants and both"
	@echo "              validation cycles (generated, bench-shaped; about 8 min);"
	@echo "              keep the run in docs/bench/ and docs/comparison/ and rewrite the README's results"
	@echo "make plant-model - re-fit the shipped GRU plant on Test_502 (about 10 minutes) and ship it"
	@echo "make policies - re-train the shipped PPO, TD3 and PPO-H2 policies on the shipped plant and the published model"
	@echo "              (about 20 minutes) and ship them"
	@echo "make sample-efficiency - learning curves, 3 seeds, with the rate-aware and the paper's observation (about 40 min)"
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
BENCH_CYCLE := docs/load_cycles/bench_cycle.csv

bench: setup
	source env.sh && run=runs/bench-$$(date +%Y%m%d-%H%M%S) && \
	python bench/run_all.py && \
	h2df agent compare --plant $(SHIPPED_PLANT) --reference generated --out $$run/compare-gru && \
	h2df agent compare --plant $(SHIPPED_PLANT) --reference $(BENCH_CYCLE) --out $$run/compare-gru_bench && \
	h2df agent compare --plant virtual --reference generated --out $$run/compare-virtual && \
	h2df agent compare --plant virtual --reference $(BENCH_CYCLE) --out $$run/compare-virtual_bench && \
	mkdir -p docs/bench && cp bench/results.json bench/results.md docs/bench/ && \
	for name in gru gru_bench virtual virtual_bench; do \
	    mkdir -p docs/comparison/$$name && \
	    cp $$run/compare-$$name/comparison.json $$run/compare-$$name/comparison.md \
	       $$run/compare-$$name/comparison_imep.png $$run/compare-$$name/comparison_limits.png docs/comparison/$$name/; \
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
# The policies train on the shipped plant and the published MATLAB model (imported from the data), each engine of the
# batch on one of them in turn; the shipped plant observes. Each takes about 6 minutes on an idle 2-core machine.
# PPO and TD3 train with the reward of docs/policies/ppo_td3.yaml (the hydrogen change weight 0.4); ppo_h2, the
# cascade's third agent, is PPO with the reward of docs/policies/ppo_h2.yaml (docs/control.md).
PUBLISHED_MODEL = $$H2DF_DATA_DIR/matlab_reference_model
policies: setup
	source env.sh && run=runs/policies-$$(date +%Y%m%d-%H%M%S) && \
	h2df plant import-matlab $(PUBLISHED_MODEL)/Par_2024_0008_0008_0271.mat \
	    $(PUBLISHED_MODEL)/2024_480_to_507_GRU_normalized_post.mat --out $$run/published_plant && \
	for algo in ppo td3; do \
	    h2df agent train --algo $$algo --seed 0 --training-plant $$run/published_plant \
	        --config docs/policies/ppo_td3.yaml --out $$run/$$algo || exit 1; \
	done && \
	h2df agent train --algo ppo --seed 0 --training-plant $$run/published_plant --config docs/policies/ppo_h2.yaml \
	    --out $$run/ppo_h2 && \
	for agent in ppo td3 ppo_h2; do \
	    rm -rf $(SHIPPED_POLICIES)/$$agent && cp -r $$run/$$agent/policy $(SHIPPED_POLICIES)/$$agent && \
	    mkdir -p docs/policies/$$agent && \
	    cp $$run/$$agent/learning_curve.* $$run/$$agent/metrics.json $$run/$$agent/config.json docs/policies/$$agent/; \
	done && echo "shipped the policies of $$run"

# Sample efficiency: 3 seeds of short runs with the rate-aware observation and with the paper's, on the shipped plant.
sample-efficiency: setup
	source env.sh && run=runs/sample-efficiency-$$(date +%Y%m%d-%H%M%S) && \
	for algo in ppo td3; do for layout in rate_aware paper; do for seed in 0 1 2; do \
	    h2df agent train --algo $$algo --seed $$seed --observation $$layout \
	        --config docs/policies/sample_efficiency/$$algo.yaml --out $$run/$$algo-$$layout-$$seed || exit 1; \
	done; done; done && \
	h2df agent curves $$run/ppo-* $$run/td3-* --out docs/policies/sample_efficiency/curves_all.png && \
	h2df agent curves $$run/ppo-* --out docs/policies/sample_efficiency/curves_ppo.png && \
	h2df agent curves $$run/td3-* --out docs/policies/sample_efficiency/curves_td3.png && \
	echo "wrote docs/policies/sample_efficiency/ (runs: $$run)"

fallback-map: setup
	source env.sh && run=runs/fallback-map-$$(date +%Y%m%d-%H%M%S) && \
	h2df agent fit-fallback --data "$$H2DF_DATA_DIR/Test_502_NoPress.mat" --out $$run && \
	rm -rf $(SHIPPED_FALLBACK_MAP) && cp -r $$run/fallback_map $(SHIPPED_FALLBACK_MAP) && \
	cp $$run/fallback_map.png docs/fallback_map.png && echo "shipped the fallback map of $$run"

clean:
	rm -rf $(VENV) ros_ws/build ros_ws/install ros_ws/log
