# make demo | make test | make ssm | make benchmark | make clean   (see README.md)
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

# The demo uses a fixed domain so that a second terminal can watch it (see README).
DEMO_DOMAIN_ID ?= 42

.PHONY: venv test demo ssm benchmark benchmark-speed benchmark-live jtml clean distclean

venv: $(STAMP)

$(STAMP):
	tools/setup_venv.sh

test: $(STAMP)
	@echo "ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) ROS_AUTOMATIC_DISCOVERY_RANGE=$(ROS_AUTOMATIC_DISCOVERY_RANGE)"
	$(PY) -m pytest tests -q

demo: $(STAMP)
	ROS_DOMAIN_ID=$(DEMO_DOMAIN_ID) $(PY) -m femtrack_ros.benchmarks.demo

ssm: $(STAMP)
	$(PY) -m femtrack_core.datasets.build_ssm

# The paper's DRR protocol, both modes, both variants (hours on 2 cores); the
# report goes to docs/benchmark/. BENCHMARK_ARGS narrows it, e.g.
# make benchmark BENCHMARK_ARGS="--patients S05 --frames 3 --modes default"
benchmark: $(STAMP)
	$(PY) -m femtrack_ros.benchmarks.validation --output docs/benchmark $(BENCHMARK_ARGS)

# Speed (issue 5): per-stage timings, frames/s and accuracy of both modes on the
# flexion variant; report in docs/benchmark/SPEED.md. E.g.
# make benchmark-speed SPEED_ARGS="--patients S05 --modes default"
benchmark-speed: $(STAMP)
	$(PY) -m femtrack_ros.benchmarks.speed --output docs/benchmark $(SPEED_ARGS)

# Live (issue 15): a 1024^2 femur sequence at 30 Hz into the node over DDS on loopback for
# 3 minutes; prints one `live: ...` line, writes docs/benchmark/live.json. E.g.
# make benchmark-live LIVE_ARGS="--seconds 60 -p queue_policy:=all"
benchmark-live: $(STAMP)
	$(PY) -m femtrack_ros.benchmarks.live --image-publisher-profile femtrack_ros/fastdds_image_publisher.xml --output docs/benchmark $(LIVE_ARGS)

# The real JTML biplane example (../shared/data/jtml-biplane-tka): tracks the
# femoral implant through its 40 frames in both modes, checks JTML's pose
# conventions against the images, writes docs/jtml/ (README.md with every
# number, overlays, our poses); a few minutes. JTML_ARGS adds options, e.g.
# make jtml JTML_ARGS="--frames 5 --modes default -o /tmp/jtml"
jtml: $(STAMP)
	$(PY) -m femtrack_ros.benchmarks.jtml -o docs/jtml --landmarks docs/jtml/clicks_frame000.yaml \
		--model-landmarks docs/jtml/femur0_landmarks.yaml $(JTML_ARGS)

# Build products and caches; the venv stays (distclean removes it too).
clean:
	rm -rf build install log .pytest_cache *.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV)
