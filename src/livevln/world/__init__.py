"""The embedded world: MuJoCo apartments, occupancy and geodesics, episodes, navigation metrics."""

import ctypes.util
import os

# MuJoCo picks its OpenGL platform when it is first imported: choose a headless one before
# that happens (EGL, else OSMesa), unless the user chose already.
if "MUJOCO_GL" not in os.environ:
    if ctypes.util.find_library("EGL"):
        os.environ["MUJOCO_GL"] = "egl"
    elif ctypes.util.find_library("OSMesa"):
        os.environ["MUJOCO_GL"] = "osmesa"
