# Two commands on a fresh machine: `make demo` and `make test` (each sets everything up first).
#
# Every venv is installed from a lock in locks/ (exact versions with hashes, made by uv's
# `uv pip compile`; `make lock` refreshes them on purpose): pip installs the lock with --no-deps,
# so nothing is resolved on the way and nothing outside the lock comes in, then the project itself
# from the locked setuptools. pyproject.toml keeps ranges for users who pip install the package.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEMO_STAMP := $(VENV)/.demo-stamp
ROBOT_VENV ?= .venv-robot
ROBOT_STAMP := $(ROBOT_VENV)/.installed-stamp
ROS2_VENV ?= .venv-ros2
ROS2_STAMP := $(ROS2_VENV)/.installed-stamp

# Headless OpenGL for MuJoCo's renderer (EGL with Mesa's software driver), from Debian.
GL_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgl1

.PHONY: demo test lint typecheck unit robot-install ros2-install lock dist clean gl-libs

gl-libs:
	@if command -v dpkg >/dev/null 2>&1 && ! dpkg -s $(GL_PACKAGES) >/dev/null 2>&1; then \
		echo "installing headless GL libraries: $(GL_PACKAGES)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
			--no-install-recommends $(GL_PACKAGES); \
	fi

# $(call locked,VENV,LOCK): the venv (made if missing) gets exactly LOCK, then the project.
PIP_QUIET := --quiet --disable-pip-version-check
define locked
	@test -x $(1)/bin/python || $(PYTHON) -m venv $(1)
	$(1)/bin/python -m pip install $(PIP_QUIET) --require-hashes --no-deps -r $(2)
	$(1)/bin/python -m pip install $(PIP_QUIET) --no-deps --no-build-isolation -e .
	$(1)/bin/python -m pip check
endef

# `make demo` needs the world and the report only (no torch: 1.5 GB for a 5 s demo);
# `make test` installs every extra. A full install also satisfies the demo.
$(DEMO_STAMP): locks/demo.txt pyproject.toml | gl-libs
	$(call locked,$(VENV),locks/demo.txt)
	@touch $(DEMO_STAMP)

$(STAMP): locks/full.txt pyproject.toml | gl-libs
	$(call locked,$(VENV),locks/full.txt)
	@touch $(STAMP) $(DEMO_STAMP)

demo: $(DEMO_STAMP)
	$(BIN)/livevln demo

test: $(STAMP) lint typecheck unit robot-install

# The robot computer's install: a venv with the [robot] extra alone drives real-time episodes
# (HTTP motion API, ROS 2 over DDS) against `livevln serve`; nothing of the simulator in it.
# Made anew, so that nothing of an earlier lock stays in it.
$(ROBOT_STAMP): locks/robot.txt pyproject.toml
	rm -rf $(ROBOT_VENV)
	$(call locked,$(ROBOT_VENV),locks/robot.txt)
	@touch $(ROBOT_STAMP)

robot-install: $(STAMP) $(ROBOT_STAMP)
	$(BIN)/python .ci/robot_install.py $(ROBOT_VENV)

# ROS 2 Jazzy's rclpy from its PyPI wheels ([robot,ros2]): the test robot that is a real rclpy
# node, and the client's rclpy backend (tests/test_ros2_rclpy.py finds it by LIVEVLN_ROS2_VENV).
$(ROS2_STAMP): locks/ros2.txt pyproject.toml
	rm -rf $(ROS2_VENV)
	$(call locked,$(ROS2_VENV),locks/ros2.txt)
	@touch $(ROS2_STAMP)

ros2-install: $(ROS2_STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks examples .ci

typecheck: $(STAMP)
	$(BIN)/mypy

unit: $(STAMP) $(ROBOT_STAMP) $(ROS2_STAMP)
	LIVEVLN_ROBOT_VENV=$(abspath $(ROBOT_VENV)) LIVEVLN_ROS2_VENV=$(abspath $(ROS2_VENV)) \
		$(BIN)/python -m pytest -q

# `make lock` resolves pyproject.toml anew to the newest versions its ranges allow, one lock per
# venv above, each subset constrained to the full lock's versions, for CPython 3.11 on x86_64 Linux.
# torch must be its CPU build (pyproject pins 2.13.0; an index's default build is a CUDA one of
# several GB): it is found through pip's find-links (PIP_FIND_LINKS, or FIND_LINKS=DIR).
UV_VERSION := 0.13.8
LOCK_VENV := .venv-lock
FIND_LINKS ?= $(PIP_FIND_LINKS)
UV_COMPILE = $(LOCK_VENV)/bin/uv pip compile --quiet --generate-hashes --python-version 3.11 \
	--python-platform x86_64-manylinux_2_28 $(if $(FIND_LINKS),--find-links $(FIND_LINKS))
FULL_EXTRAS := dev sim report hf robot ray serve mcap metrics

lock:
	@test -x $(LOCK_VENV)/bin/uv || { $(PYTHON) -m venv $(LOCK_VENV) && \
		$(LOCK_VENV)/bin/python -m pip install $(PIP_QUIET) uv==$(UV_VERSION); }
	$(UV_COMPILE) --upgrade pyproject.toml locks/build.in $(FULL_EXTRAS:%=--extra %) -o locks/full.txt
	@grep -q '^torch==[0-9.]*+cpu ' locks/full.txt || { echo "make lock: torch did not resolve \
	to its CPU build; set FIND_LINKS to a folder or page that has it" >&2; exit 1; }
	$(UV_COMPILE) pyproject.toml locks/build.in --extra sim --extra report -c locks/full.txt \
		-o locks/demo.txt
	$(UV_COMPILE) pyproject.toml locks/build.in --extra robot -c locks/full.txt -o locks/robot.txt
	$(UV_COMPILE) pyproject.toml locks/build.in --extra robot --extra ros2 -c locks/full.txt \
		-o locks/ros2.txt

# A wheel of the package for a robot computer: pip install './dist/livevln-*.whl[robot]'.
dist: $(STAMP)
	rm -rf dist && $(BIN)/python -m pip wheel $(PIP_QUIET) --no-deps --no-build-isolation \
		-w dist .

clean:
	rm -rf $(VENV) $(ROBOT_VENV) $(ROS2_VENV) $(LOCK_VENV) runs dist build .pytest_cache \
		.mypy_cache .ruff_cache
