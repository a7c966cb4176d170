"""The Metaworld suite (Farama Metaworld v3, MT10 by default) behind the tabletop's env / expert interface."""

from worldpilot.sim.metaworld.env import ACTION_NAMES, MAX_STEPS, STATE_NAMES, MetaworldEnv
from worldpilot.sim.metaworld.expert import MetaworldExpert, make_expert, policy_for
from worldpilot.sim.metaworld.tasks import ALL_TASKS, MT10, TRAIN_INSTRUCTIONS

__all__ = ["ACTION_NAMES", "ALL_TASKS", "MAX_STEPS", "MT10", "STATE_NAMES", "TRAIN_INSTRUCTIONS", "MetaworldEnv",
           "MetaworldExpert", "make_expert", "policy_for"]
