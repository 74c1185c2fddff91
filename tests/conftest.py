"""Shared test setup: render through Mesa's EGL (dm-control would otherwise try GLFW, which needs X)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
