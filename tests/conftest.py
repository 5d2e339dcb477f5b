"""Shared test setup: headless rendering on the CPU before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
