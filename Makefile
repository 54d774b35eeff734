# Two commands do all the set-up on a fresh Debian 12 machine (root, package registries only):
#   make demo   - the main job against the mock PSM
#   make test   - every test (pytest for the pure core, rostest for the ROS nodes)
# Both are idempotent: apt packages, the venv and the catkin workspace are made only when missing
# or out of date. Afterwards `source build/catkin_ws/devel/setup.bash` gives a ROS shell.
SHELL := /bin/bash
.DEFAULT_GOAL := help

ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
BUILD := $(ROOT)/build
VENV := $(BUILD)/venv
WS := $(BUILD)/catkin_ws
PY := $(VENV)/bin/python3
SETUP := $(WS)/devel/setup.bash
ARGS ?=
PYTEST_ARGS ?=

APT_PACKAGES := python3-rospy python3-rostest python3-roslaunch python3-rosmaster rosout ros-core \
  python3-pykdl python3-sensor-msgs python3-geometry-msgs python3-std-msgs ros-std-msgs \
  python3-visualization-msgs python3-rosbag python3-genpy catkin librostest-dev python3-venv \
  python3-catkin-pkg python3-rospkg ros-message-generation ros-message-runtime \
  ros-sensor-msgs ros-geometry-msgs ros-visualization-msgs python3-rosgraph-msgs libstd-msgs-dev cmake g++ \
  nftables iproute2

# Everything that is the package, linked one by one into the workspace (not the checkout as a
# whole: the workspace lives inside it, and rosrun would then find every script twice).
PKG_ITEMS := package.xml CMakeLists.txt setup.py src scripts launch config urdf msg test env-hooks docs policies

.PHONY: help setup apt venv workspace test pytest rostest net-test demo bench clean

help:
	@echo "make demo    run the hybrid localisation against the mock PSM (ARGS='...' for roslaunch)"
	@echo "make test    run every test"
	@echo "make net-test  the robot network in namespaces, with and without the firewall (root)"
	@echo "make setup   only install and build (apt, venv, catkin workspace)"

setup: workspace

apt: $(BUILD)/.apt.stamp
$(BUILD)/.apt.stamp: Makefile
	@mkdir -p $(BUILD)
	@missing=$$(for p in $(APT_PACKAGES); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q "install ok installed" || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "[setup] installing Debian packages:" $$missing; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	@touch $@

venv: $(VENV)/.stamp
$(VENV)/.stamp: requirements.txt $(BUILD)/.apt.stamp
	@echo "[setup] Python venv in $(VENV)"
	@test -x $(PY) || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	@$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	@touch $@

workspace: $(WS)/.stamp
$(WS)/.stamp: $(VENV)/.stamp $(wildcard msg/*.msg) CMakeLists.txt package.xml setup.py $(wildcard scripts/*.py) $(wildcard test/*.test)
	@echo "[setup] catkin workspace in $(WS)"
	@mkdir -p $(WS)/src/dvrk_radioguide
	@for item in $(PKG_ITEMS); do ln -sfn $(ROOT)/$$item $(WS)/src/dvrk_radioguide/$$item; done
	@if [ -d $(WS)/src/crtk_msgs ] || ! (unset ROS_PACKAGE_PATH; rospack find crtk_msgs >/dev/null 2>&1); then \
	  if [ ! -d $(WS)/src/crtk_msgs ]; then echo "[setup] no crtk_msgs found: building the stand-in from msg_fallback/"; fi; \
	  rm -rf $(WS)/src/crtk_msgs && cp -r $(ROOT)/msg_fallback/crtk_msgs $(WS)/src/crtk_msgs && rm -f $(WS)/src/crtk_msgs/CATKIN_IGNORE; \
	fi
	@cd $(WS) && catkin_make -DPYTHON_EXECUTABLE=$(PY) -DDVRK_RADIOGUIDE_VENV=$(VENV) -DCATKIN_ENABLE_TESTING=ON > $(WS)/catkin_make.log 2>&1 \
	  || { tail -40 $(WS)/catkin_make.log; echo "[setup] catkin_make failed: see $(WS)/catkin_make.log"; exit 1; }
	@touch $@

test: workspace
	@bash $(ROOT)/test/run_all.sh

pytest: workspace
	@source $(SETUP) && cd $(ROOT) && python3 -m pytest -q test $(PYTEST_ARGS)

rostest: workspace
	@source $(SETUP) && python3 $(ROOT)/test/run_rostests.py

# The two-computer set-up in network namespaces with and without docs/security.md's firewall
# (test/net/run_net_test.sh). Needs root and `ip netns`; fails saying so otherwise. `make test`
# runs it when it can and says in one line why not when it cannot.
net-test: workspace
	@bash $(ROOT)/test/net/run_net_test.sh

# The localisation node on the mock PSM, headless with auto_confirm; prints the run's summary and
# record folder and exits 0 only when the run localised the source (roslaunch's status does not
# carry the node's: scripts/run_demo.py reads the record's summary.json).
# The demo binds to loopback and uses a master of its own on port 11351 (DEMO_MASTER_URI), so it
# never joins a robot's master, even one running on this machine (docs/security.md).
DEMO_MASTER_URI ?= http://127.0.0.1:11351
demo: workspace
	@source $(SETUP) && unset ROS_HOSTNAME && export ROS_IP=127.0.0.1 ROS_MASTER_URI=$(DEMO_MASTER_URI) && \
	  python3 $(ROOT)/scripts/run_demo.py $(ARGS)

bench: workspace
	@source $(SETUP) && python3 $(ROOT)/scripts/benchmark_foundation.py

clean:
	rm -rf $(WS)
