"""Test session set-up: pick a headless OpenGL platform before any test imports mujoco."""

import livevln.world  # noqa: F401
