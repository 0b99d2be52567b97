"""Simulated devices.

MuJoCo picks its OpenGL backend when it is first imported; offscreen rendering (the
simulated camera) needs EGL or OSMesa on a machine without a display, so EGL is the default
unless ``MUJOCO_GL`` says otherwise.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
