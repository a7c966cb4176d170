"""The tabletop benchmark: a MuJoCo CPU stand-in for LIBERO / LIBERO-Plus (env, task suite, scripted experts)."""

from worldpilot.sim.tabletop.env import STATE_NAMES, TabletopEnv
from worldpilot.sim.tabletop.expert import ScriptedExpert, make_expert
from worldpilot.sim.tabletop.tasks import TASKS, TRAIN_INSTRUCTIONS, TaskSpec

__all__ = ["STATE_NAMES", "TASKS", "TRAIN_INSTRUCTIONS", "ScriptedExpert", "TabletopEnv", "TaskSpec", "make_expert"]
