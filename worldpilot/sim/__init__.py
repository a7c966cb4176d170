"""Simulation: the tabletop benchmark (`worldpilot.sim.tabletop`) and its LIBERO-Plus-style perturbations.

Headless rendering defaults: EGL, and llvmpipe drawing in the calling thread (at 64 x 64 its worker threads
cost more than they save on a small CPU). Both only apply when the variables are not already set and MuJoCo
has not been imported yet.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("LP_NUM_THREADS", "0")
