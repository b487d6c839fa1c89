"""Scripted expert: nominal placements on shared starts, deliberate failures labelled as such."""
from __future__ import annotations

import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim.env import make_env
from hapticwam.sim.expert import ScriptedExpert, min_jerk, run_expert_episode

SHARED_STARTS = (101, 102, 103)
FAILURE_SEED = 101
ACTION_HZ = schema.RATES["action"]

_ENVS: dict = {}
_RUNS: dict = {}


def episode(task: str, seed: int, kind: str = "nominal", failure_mode: str | None = None) -> dict:
    """Run (once per module) an expert episode on a per-task recording env; a plain summary."""
    key = (task, seed, kind, failure_mode)
    if key not in _RUNS:
        env = _ENVS.get(task)
        if env is None:
            env = _ENVS[task] = make_env(task, SimConfig(render=False), record=True)
        o, n, ex = run_expert_episode(env, seed, kind, failure_mode)
        _RUNS[key] = dict(outcome=o, n=n, f_target=ex.f_target, hidden=env.hidden,
                          guard=env.executor.guard.tripped, arrays=env.episode_arrays(),
                          tracking=np.asarray(env.tracking_errors))
    return _RUNS[key]


def test_min_jerk_profile():
    s = np.linspace(0, 1, 101)
    y = np.array([min_jerk(x) for x in s])
    assert (y[0], y[50], y[-1]) == (0.0, pytest.approx(0.5), 1.0)
    assert np.all(np.diff(y) >= 0)
    assert min_jerk(-1.0) == 0.0 and min_jerk(2.0) == 1.0


@pytest.mark.parametrize("task", schema.TASKS)
@pytest.mark.parametrize("seed", SHARED_STARTS)
def test_nominal_expert_places_on_shared_starts(task, seed):
    r = episode(task, seed)
    o, hp = r["outcome"], r["hidden"]
    assert (o.level, o.success, o.placed, o.grasp_label) == (3, True, True, "clean"), o
    assert not o.damaged and not o.cracked and not r["guard"]
    # the grip it chose is inside the seed's feasible window, and the sensors saw that grip
    assert hp.min_grip_n < r["f_target"] < hp.crush_n
    assert 0.9 * r["f_target"] < o.pinch_peak_n < hp.crush_n
    assert r["n"] / ACTION_HZ < 14.0
    assert r["tracking"].max() < 0.02


@pytest.mark.parametrize("task", schema.TASKS)
def test_over_grasp_is_labelled_damaged_and_cracks_eggs(task):
    r = episode(task, FAILURE_SEED, "failure", "over_grasp")
    o, hp = r["outcome"], r["hidden"]
    assert r["f_target"] > 1.2 * hp.crush_n
    assert o.pinch_peak_n > hp.crush_n
    assert o.damaged and not o.success and o.level <= 2
    assert o.grasp_label == "over_grasp"
    assert o.cracked == (task == "egg")


@pytest.mark.parametrize("task", schema.TASKS)
def test_under_grasp_is_labelled_not_lifted(task):
    r = episode(task, FAILURE_SEED, "failure", "under_grasp")
    o, hp = r["outcome"], r["hidden"]
    assert r["f_target"] < 0.6 * hp.min_grip_n
    assert o.touched and not o.lifted and not o.damaged and not o.success
    assert o.level <= 1
    assert o.grasp_label == "under_grasp"


def test_same_seed_gives_the_same_episode():
    """A fresh env replays egg 103 bit for bit as the shared env did after other episodes
    (nothing leaks from one episode into the next)."""
    for s in SHARED_STARTS:
        shared = episode("egg", s)
    fresh_env = make_env("egg", SimConfig(render=False), record=True)
    o, n, _ = run_expert_episode(fresh_env, SHARED_STARTS[-1])
    fresh = fresh_env.episode_arrays()
    assert n == shared["n"] and o.to_dict() == shared["outcome"].to_dict()
    assert sorted(fresh) == sorted(shared["arrays"])
    for k in fresh:
        assert np.array_equal(fresh[k], shared["arrays"][k], equal_nan=True), k


def test_expert_rejects_unknown_kinds():
    env = make_env("egg", SimConfig(render=False))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="kind"):
        ScriptedExpert(env, "teleop")
    with pytest.raises(ValueError, match="failure_mode"):
        ScriptedExpert(env, "failure", "drop")
