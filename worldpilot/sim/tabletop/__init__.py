"""The tabletop benchmark: a MuJoCo CPU stand-in for LIBERO / LIBERO-Plus (env, task suite, scripted experts)."""

from worldpilot.sim.tabletop.env import ACTION_NAMES, STATE_NAMES, TabletopEnv
from worldpilot.sim.tabletop.expert import ScriptedExpert, expert_steps, make_expert
from worldpilot.sim.tabletop.layout import Episode, sample_episode
from worldpilot.sim.tabletop.tasks import TASKS, TRAIN_INSTRUCTIONS, TaskSpec

__all__ = [
    "ACTION_NAMES",
    "STATE_NAMES",
    "TASKS",
    "TRAIN_INSTRUCTIONS",
    "Episode",
    "ScriptedExpert",
    "TabletopEnv",
    "TaskSpec",
    "expert_steps",
    "make_expert",
    "sample_episode",
]
