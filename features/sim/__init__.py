"""Simulated ALOHA benchmark: LeRobot datasets with real failures, retries and takeovers.

scene.py     the gym-aloha scenes in MuJoCo: the MuJoCo 3 fixes, stage reward, cameras
policies.py  scripted waypoint policies and the perturbations that make them fail
physics.py   a plan through the physics: the policy's (end-effector) pass, the recorded replay
truth.py     ground truth from the recorded physics: stages, mistakes, t_fail, intervals
episodes.py  the episode kinds and how their plans are drawn
writer.py    the LeRobot dataset (lerobot's writer) and the annotation tables beside it
generate.py  one dataset from a seed; `vf sim` (vfjax/cli/sim.py) calls it

docs/sim.md describes the data and every choice.
"""

import os

# Headless OpenGL, chosen before anything imports mujoco (it reads MUJOCO_GL once, at import):
# EGL by default, or MUJOCO_GL=osmesa; both are Mesa's software renderer on a machine without a
# GPU. PyOpenGL must use the same platform, else its calls fail without a display.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
