"""The LIBERO suite (libero_spatial / object / goal / 10 on robosuite; LIBERO-Object by default) behind the suites'
env / expert interface. The simulator is the optional `libero` extra; it is imported when the first env is built."""

from worldpilot.sim.libero.env import ACTION_NAMES, STATE_NAMES, LiberoEnv
from worldpilot.sim.libero.expert import LiberoObjectExpert, make_expert
from worldpilot.sim.libero.tasks import ALL_TASKS, DEFAULT_TASKS, MAX_STEPS, SUITES

__all__ = ["ACTION_NAMES", "ALL_TASKS", "DEFAULT_TASKS", "MAX_STEPS", "STATE_NAMES", "SUITES", "LiberoEnv",
           "LiberoObjectExpert", "make_expert"]
