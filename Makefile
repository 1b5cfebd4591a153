# make demo | make test | make ssm | make clean   (see README.md)
# The first target run creates .venv (tools/setup_venv.sh); later runs skip the
# setup while requirements.lock, package.xml, CMakeLists.txt, pyproject.toml,
# tools/setup_venv.sh and msg_defs/ are unchanged (the stamp is named by their hash).

SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
SETUP_HASH := $(shell tools/setup_venv.sh --print-hash)
STAMP := $(VENV)/.femtrack-setup-$(SETUP_HASH)

# DDS discovery stays on this machine; each run gets a domain of its own unless
# ROS_DOMAIN_ID is already set (e.g. by .ci/run).
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
ifndef ROS_DOMAIN_ID
ROS_DOMAIN_ID := $(shell echo $$(( RANDOM % 100 + 1 )))
endif
export ROS_DOMAIN_ID

.PHONY: venv test demo ssm clean distclean

venv: $(STAMP)

$(STAMP):
	tools/setup_venv.sh

test: $(STAMP)
	@echo "ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) ROS_AUTOMATIC_DISCOVERY_RANGE=$(ROS_AUTOMATIC_DISCOVERY_RANGE)"
	$(PY) -m pytest tests -q

demo: $(STAMP)
	$(PY) -m femtrack_core.demo

ssm: $(STAMP)
	$(PY) -m femtrack_core.build_ssm

# Build products and caches; the venv stays (distclean removes it too).
clean:
	rm -rf build install log .pytest_cache *.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
