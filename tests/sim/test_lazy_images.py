"""Images drawn on demand (``HapticEnv.image_demand``): a policy reads exactly the full-rate images
of the same instant, the rig draws far fewer, and the recording drops only the scene video."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.sim.collect import record_episode
from hapticwam.sim.env import make_env
from hapticwam.sim.expert import ExpertTraces

TASK, SEED = "carton", 101
SIM = SimConfig(episode_seconds=6.5)     # the expert closes on the object at about 4.5 s


class ReadsImagesEvery3:
    """Replays the expert's rows; every third step it 'replans' and keeps the images it read."""

    def __init__(self, rows):
        self.rows, self.i, self.seen = rows, 0, []

    def image_keys(self):
        return ("rgb", "gel") if self.i % 3 == 0 else ()

    def __call__(self, obs):
        if self.i % 3 == 0:
            self.seen.append((float(obs["t"]), obs["rgb"].copy(), obs["gel"].copy()))
        row = self.rows[min(self.i, len(self.rows) - 1)]
        self.i += 1
        return row


@pytest.fixture(scope="module")
def runs():
    rows = ExpertTraces(dataclasses.replace(SIM, render=False)).get(TASK, SEED)["actions"]
    env = make_env(TASK, SIM, record=True)
    calls = {"n": 0}
    real = env.renderer.render

    def counted():
        calls["n"] += 1
        return real()

    env.renderer.render = counted
    out = {}
    try:
        for mode in ("full", "lazy"):
            pol = ReadsImagesEvery3(rows)
            calls["n"] = 0
            arrays, meta = record_episode(env, SEED, source="eval", policy_fn=pol,
                                          image_fn=pol.image_keys if mode == "lazy" else None)
            out[mode] = (pol.seen, arrays, meta, calls["n"])
        assert env.image_demand is None          # record_episode restores the full-rate rig
    finally:
        env.close()
    return out


def test_the_policy_reads_the_full_rate_images(runs):
    full, lazy = runs["full"][0], runs["lazy"][0]
    assert len(full) == len(lazy) > 10
    for (tf, rf, gf), (tl, rl, gl) in zip(full, lazy):
        assert tf == tl
        np.testing.assert_array_equal(rf, rl)
        np.testing.assert_array_equal(gf, gl)
    assert any(g.any() for _, _, g in lazy)           # contact: the gel images are not blank
    assert len({r.tobytes() for _, r, _ in lazy}) > 5  # the scene image moves with the arm


def test_fewer_renders_and_the_same_episode_but_its_video(runs):
    _, af, mf, nf = runs["full"]
    _, al, ml, nl = runs["lazy"]
    assert nl <= len(runs["lazy"][0]) < nf / 2         # one render per replan at most
    assert "rgb" in mf["streams_present"] and "rgb" not in ml["streams_present"]
    assert mf["outcome"] == ml["outcome"]
    for k in af:
        if k.startswith("rgb/") or k == "tactile/gel":
            continue
        np.testing.assert_array_equal(af[k], al[k], err_msg=k)
    assert not al["tactile/gel"].any()                 # not drawn, so not recorded


def test_unknown_image_key_is_refused():
    env = make_env(TASK, SIM)
    try:
        env.image_demand = lambda: ("depth",)
        with pytest.raises(ValueError, match="image_demand.*depth"):
            env.reset(seed=SEED)
    finally:
        env.close()
