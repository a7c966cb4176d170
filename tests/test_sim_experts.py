"""Scripted experts solve every task, with and without executed-action noise."""

import numpy as np
import pytest

from worldpilot.sim.tabletop import TASKS, TabletopEnv, make_expert
from worldpilot.sim.tabletop import scene as S


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_solves_task(task):
    env = TabletopEnv(task)
    for seed, noise in ((0, 0.0), (1, 0.0), (2, 0.2)):
        obs, _ = env.reset(seed=seed)
        expert = make_expert(env, noise=noise, seed=seed)
        noisy_steps = 0
        for _ in range(env.max_steps):
            executed, clean = expert.act_pair(obs)
            assert clean.shape == (5,) and clean.dtype == np.float32 and np.abs(clean).max() <= 1
            noisy_steps += int(not np.array_equal(executed, clean))
            obs, _, terminated, truncated, info = env.step(executed)
            if terminated or truncated:
                break
        assert info["success"], f"{task} seed {seed} noise {noise}: stuck in phase {expert.phase}"
        assert (noisy_steps > 0) == (noise > 0)
    env.close()


def test_expert_replans_on_new_episode():
    env = TabletopEnv("stack")
    expert = make_expert(env)
    obs, _ = env.reset(seed=0)
    expert.act(obs)
    first = expert.phases
    obs, _ = env.reset(seed=1)
    expert.act(obs)  # no explicit reset(): the expert notices the new episode
    assert expert.phases is not first and expert.phase == "above"
    env.close()


def test_expert_recovers_a_dropped_object():
    env = TabletopEnv("pick_place")
    obs, _ = env.reset(seed=3)
    expert = make_expert(env)
    target, dropped = env.episode.target, False
    for _ in range(env.max_steps):
        if expert.phase == "carry" and not dropped:  # knock it out of the hand onto the table
            qa = env.ids.object_qpos[target]
            env.data.qpos[qa : qa + 3] = (*env.initial_object_pos(target)[:2], S.OBJECT_HALF + 0.001)
            env.data.qvel[env.ids.object_qvel[target] : env.ids.object_qvel[target] + 6] = 0
            dropped = True
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    assert dropped and info["success"] and expert._retries >= 1
    env.close()


def test_kicks_put_descents_off_line_and_the_expert_still_corrects():
    """DART-style kicks: the clean expert descends within 1 cm of the target; with kicks a good share of descent
    steps are 1-4 cm off, and the expert still succeeds (its recorded action is the correction)."""
    from worldpilot.sim.tabletop.tasks import SUCCESS

    env = TabletopEnv("pick_place", image_size=16)
    off = {0.0: [], 0.3: []}
    wins = {0.0: 0, 0.3: 0}
    try:
        for kick in off:
            for s in range(6):
                env.reset(seed=s)
                expert = make_expert(env, noise=0.2, seed=s, kick=kick)
                for _ in range(env.max_steps):
                    e, clean = expert.act_pair()
                    if expert.phase == "descend":
                        off[kick].append(float(np.hypot(*(env.object_pos(env.episode.target) - env.tcp)[:2])))
                    if env._advance(e):
                        break
                wins[kick] += bool(SUCCESS["pick_place"](env))
    finally:
        env.close()
    share = {k: float(np.mean(np.array(v) > 0.01)) for k, v in off.items()}
    assert share[0.0] < 0.1, share
    assert share[0.3] > 0.15, share
    assert wins == {0.0: 6, 0.3: 6}, wins

