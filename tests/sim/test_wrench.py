"""Arm-side wrench estimate (actuator effort minus inverse dynamics): payload weight, rest, noise."""
from __future__ import annotations

import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim.env import HOME_APERTURE, make_env
from hapticwam.sim.expert import ScriptedExpert
from hapticwam.sim.tasks import G

PAYLOAD_KG = 0.4
PAYLOAD_REL_TOL = 0.15          # the bound
HOLD_S = 1.0                    # hold still this long ...
AVERAGE_S = 0.5                 # ... and average the estimate over its last 0.5 s
TICKS = int(round(AVERAGE_S * schema.RATES["wrench"]))          # 62 controller ticks
HOLD = np.array([0, 0, 0, 0, 0, 0, HOME_APERTURE], np.float32)


@pytest.fixture(scope="module")
def env():
    e = make_env("waffles", SimConfig(render=False))
    yield e
    e.close()


def hold_still(env, aperture: float, seconds: float = HOLD_S) -> np.ndarray:
    """Zero pose deltas for ``seconds``; returns the per-tick estimates of the last AVERAGE_S (T, 6)."""
    a = np.concatenate([np.zeros(6), [aperture]]).astype(np.float32)
    ticks = []
    for _ in range(int(round(seconds * schema.RATES["action"]))):
        obs, *_ = env.step(a)
        ticks.append(obs["wrench_hist"][-12:])          # the 12 controller ticks of this step
    return np.concatenate(ticks)[-TICKS:]


def payload_change(env, seed: int, mass: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """Mean estimate held still before the grasp and held still after the lift (each (6,))."""
    env.reset(seed=seed, options={"hidden": {"mass": mass}})
    ex = ScriptedExpert(env, "nominal", seed=seed)
    while ex.phase != "close":                        # approach + descend, gripper still open
        env.step(ex.act())
    before = hold_still(env, ex.aperture).mean(axis=0)
    while not (ex.phase == "post" and ex.seg_i >= 2):  # close, settle, lift
        env.step(ex.act())
    held = hold_still(env, ex.aperture).mean(axis=0)
    return before, held, env.monitor.out.lifted


@pytest.mark.parametrize("seed", [101, 102])
def test_known_payload_gives_its_weight_within_15_percent(env, seed):
    before, held, lifted = payload_change(env, seed, PAYLOAD_KG)
    assert lifted and env.hidden.mass == PAYLOAD_KG
    dfz = held[2] - before[2]
    weight = -PAYLOAD_KG * G
    assert dfz == pytest.approx(weight, rel=PAYLOAD_REL_TOL), \
        f"estimated payload {dfz:.3f} N vs {weight:.3f} N ({100 * (dfz / weight - 1):+.1f} %)"
    # no spurious horizontal force from a vertical load
    assert np.all(np.abs(held[:2] - before[:2]) < 0.5)


def test_estimate_at_rest_is_near_zero_noisy_and_filtered(env):
    env.reset(seed=101)
    w = hold_still(env, HOME_APERTURE, seconds=1.5)
    mean, sd = w.mean(axis=0), w.std(axis=0)
    assert np.all(np.abs(mean[:3]) < 0.5), mean
    assert np.all(np.abs(mean[3:]) < 0.1), mean
    # the "motor current" signal is noisy (not a perfect sensor), the low-pass keeps it usable
    assert np.all(sd[:3] > 0.02) and np.all(sd[:3] < 1.0), sd


def test_estimate_is_sane_from_the_first_tick(env):
    """The arm starts at rest with no contact, so the estimate of every tick -- including the
    t = 0 sample that reset() puts in wrench_hist and in the recorded wrench stream -- must be
    small.  (Reading qfrc_actuator before the first controller tick has written ctrl gives the
    effort of the servos pulling towards q = 0.)"""
    obs, _ = env.reset(seed=101)
    first = obs["wrench_hist"][-1]
    assert np.all(np.abs(first[:3]) < 2.0), f"wrench estimate at t = 0: {np.round(first, 2)}"
    obs, *_ = env.step(HOLD)
    assert np.all(np.abs(obs["wrench_hist"][-12:, :3]) < 2.0), np.round(obs["wrench_hist"][-12:, :3], 1)


def test_estimate_is_deterministic_per_seed(env):
    traces = []
    for _ in range(2):
        env.reset(seed=7)
        traces.append(hold_still(env, HOME_APERTURE, seconds=0.5))
    assert np.array_equal(traces[0], traces[1])
