# ekf_slam_ros developer targets. Every target installs into .venv first (editable).
# DDS discovery stays on this machine and each run gets its own domain, so parallel runs and
# the network never hear each other. The node itself forces neither.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell python3 -c 'import random; print(random.randint(1, 100))')
export PYTHONHASHSEED := 0

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test test-slow bench lint clean

install: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

demo: install
	$(PY) -m ekf_slam_ros.demo --out out/demo

test: install
	$(PY) -m pytest -q -m "not slow" test

test-slow: install
	$(PY) -m pytest -q -m slow test

# Node run and soak lengths (s); e.g. `make bench BENCH_SOAK_S=120` for a shorter soak.
BENCH_NODE_S ?= 60
BENCH_SOAK_S ?= 600

bench: install
	$(PY) -m ekf_slam_ros.bench all --json bench.json --duration $(BENCH_NODE_S) \
		--soak-duration $(BENCH_SOAK_S)

lint: install
	$(PY) -m pytest -q test/test_flake8.py test/test_pep257.py

clean:
	rm -rf $(VENV) build install log out bench.json bench_out *.egg-info
