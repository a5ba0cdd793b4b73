"""Headless MuJoCo rendering for the data tests; must run before mujoco is imported."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
