"""Tasks: hidden per-seed physics, start poses, outcome levels and grasp labels."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim import tasks
from hapticwam.sim.env import make_env
from hapticwam.sim.expert import ScriptedExpert
from hapticwam.data.tasks import get_task
from hapticwam.sim.scene import START_CENTER

SEEDS = range(200)


@pytest.mark.parametrize("task", schema.TASKS)
def test_hidden_physics_is_deterministic_per_seed_and_within_ranges(task):
    draws = [tasks.sample_task(task, s) for s in SEEDS]
    again = [tasks.sample_task(task, s) for s in SEEDS]
    assert draws == again
    hp = np.array([[h.mass, h.friction, h.softness, h.crush_n / h.min_grip_n] for h, _ in draws])  # (200, 4)
    ranges = get_task(task).hidden_ranges
    for j, key in enumerate(("mass", "friction", "softness", "crush_ratio")):
        lo, hi = ranges[key]
        assert hp[:, j].min() >= lo and hp[:, j].max() <= hi, key
        # the draws cover the range (uniform): 200 samples reach both ends' 10 %
        assert hp[:, j].min() < lo + 0.1 * (hi - lo) and hp[:, j].max() > hi - 0.1 * (hi - lo), key
    assert len({tuple(r) for r in hp}) == len(SEEDS)                       # every seed differs
    starts = np.array([[p.x, p.y, p.yaw] for _, p in draws])
    assert np.all(np.abs(starts[:, :2] - START_CENTER) <= tasks.START_JITTER)
    assert np.all(np.abs(starts[:, 2]) <= tasks.START_YAW)


@pytest.mark.parametrize("task", schema.TASKS)
def test_touch_physics_spreads_the_grip_and_couples_stiffness_and_friction_to_it(task):
    """``physics="touch"`` (issue 16): the minimum grip log-uniform over its range, a crush window about
    twice it, the firm-grip objects stiff and slippery; the start pose is the uniform physics' one."""
    tr = get_task(task).touch
    draws = [tasks.sample_task(task, s, "touch") for s in SEEDS]
    assert draws == [tasks.sample_task(task, s, "touch") for s in SEEDS]
    assert [p for _, p in draws] == [tasks.sample_task(task, s)[1] for s in SEEDS]
    g = np.array([h.min_grip_n for h, _ in draws])
    ratio = np.array([h.crush_n / h.min_grip_n for h, _ in draws])
    soft = np.array([h.softness for h, _ in draws])
    mu = np.array([h.friction for h, _ in draws])
    assert g.min() >= tr.grip[0] - 1e-9 and g.max() <= tr.grip[1] + 1e-9
    lg = np.log(g / tr.grip[0]) / np.log(tr.grip[1] / tr.grip[0])             # the latent u, in [0, 1]
    assert lg.min() < 0.1 and lg.max() > 0.9 and abs(np.median(lg) - 0.5) < 0.1
    assert ratio.min() >= tr.crush_ratio[0] and ratio.max() <= tr.crush_ratio[1]
    assert soft.min() >= tr.softness[0] and soft.max() <= tr.softness[1]
    assert mu.min() >= tr.friction[0] and mu.max() <= tr.friction[1]
    # a firm grip goes with a stiff (small time constant) and slippery object
    assert np.corrcoef(lg, np.log(soft))[0, 1] < -0.8 and np.corrcoef(lg, np.log(mu))[0, 1] < -0.8
    # no single force suits more than about half of the seeds: the best F inside [1.3 F_min, crush]
    fs = np.geomspace(tr.grip[0], tr.grip[1] * tr.crush_ratio[1], 200)
    best = max(np.mean((f >= 1.3 * g) & (f <= g * ratio)) for f in fs)
    assert best < 0.5, best


def test_physics_is_checked_where_it_is_given():
    with pytest.raises(ValueError, match=r"physics: expected one of \('uniform', 'touch'\), got 'hard'"):
        tasks.sample_task("egg", 1, "hard")
    with pytest.raises(ValueError, match="SimConfig.physics must be one of"):
        SimConfig(physics="hard")


@pytest.mark.parametrize("task", schema.TASKS)
def test_the_scene_image_does_not_show_the_touch_physics(task):
    """The two ends of the touch variant's ranges, from the same start: the scene camera's frames are
    identical pixel for pixel at the start and after a second of the object resting on the table."""
    tr = get_task(task).touch
    env = make_env(task, SimConfig(physics="touch"))
    light = dict(mass=2 * tr.friction[1] * tr.grip[0] / tasks.G, friction=tr.friction[1], softness=tr.softness[1],
                 crush_n=tr.grip[0] * tr.crush_ratio[0])                     # u = 0: light, grippy, soft
    heavy = dict(mass=2 * tr.friction[0] * tr.grip[1] / tasks.G, friction=tr.friction[0], softness=tr.softness[0],
                 crush_n=tr.grip[1] * tr.crush_ratio[1])                     # u = 1: heavy, slippery, stiff
    frames = []
    for h in (light, heavy):
        obs, _ = env.reset(seed=101, options={"hidden": h})
        first = obs["rgb"].copy()
        hold = np.concatenate([np.zeros(6), [obs["prev_action"][6]]]).astype(np.float32)
        for _ in range(10):
            obs, *_ = env.step(hold)
        frames.append((first, obs["rgb"].copy()))
        assert env.hidden.mass == h["mass"]
    env.close()
    assert np.array_equal(frames[0][0], frames[1][0]) and np.array_equal(frames[0][1], frames[1][1])


def test_tasks_draw_independent_physics_for_the_same_seed():
    a, _ = tasks.sample_task("waffles", 5)
    b, _ = tasks.sample_task("carton", 5)
    lo_a = get_task("waffles").hidden_ranges["friction"]
    lo_b = get_task("carton").hidden_ranges["friction"]
    assert (a.friction - lo_a[0]) / (lo_a[1] - lo_a[0]) != pytest.approx((b.friction - lo_b[0]) / (lo_b[1] - lo_b[0]))


def test_min_grip_is_the_two_pad_friction_hold():
    hp = tasks.HiddenPhysics(mass=0.3, friction=0.5, softness=0.01, crush_n=15.0)
    assert hp.min_grip_n == pytest.approx(0.3 * 9.81 / (2 * 0.5))
    assert hp.to_dict()["min_grip_n"] == pytest.approx(hp.min_grip_n)
    # every seed is feasible: the window [min grip, crush] is open, with a margin
    for task in schema.TASKS:
        ratio = [h.crush_n / h.min_grip_n for h, _ in (tasks.sample_task(task, s) for s in range(1000))]
        assert min(ratio) >= get_task(task).hidden_ranges["crush_ratio"][0] > 1.4, (task, min(ratio))
        # ... but where the window lies varies several-fold between seeds (touch matters)
        lo = [h.min_grip_n for h, _ in (tasks.sample_task(task, s) for s in range(1000))]
        assert max(lo) / min(lo) > 3.0, task


def test_unknown_task_is_rejected():
    with pytest.raises(ValueError, match="unknown task"):
        tasks.sample_task("cup", 0)


@pytest.fixture(scope="module")
def waffles_env():
    e = make_env("waffles", SimConfig(render=False))
    yield e
    e.close()


def test_reset_writes_the_seed_physics_into_the_model(waffles_env):
    env = waffles_env
    m, g, b = env.model, env.scene.object_geom, env.scene.object_body
    inertia_per_kg = None
    for seed in (3, 4):
        env.reset(seed=seed)
        hp, start = tasks.sample_task("waffles", seed)
        assert env.hidden == hp
        assert m.body_mass[b] == pytest.approx(hp.mass)
        assert m.geom_friction[g][0] == pytest.approx(hp.friction)
        assert m.geom_solref[g] == pytest.approx([hp.softness, 1.0])
        ipk = m.body_inertia[b] / hp.mass
        inertia_per_kg = ipk if inertia_per_kg is None else inertia_per_kg
        assert ipk == pytest.approx(inertia_per_kg)                       # inertia scales with mass
        pos = env.data.xpos[b]
        assert pos[:2] == pytest.approx([start.x, start.y], abs=1e-6)
        assert pos[2] == pytest.approx(get_task("waffles").object.size[2] + 0.0005, abs=1e-6)
        R = env.data.xmat[b].reshape(3, 3)
        assert np.arctan2(R[1, 0], R[0, 0]) == pytest.approx(start.yaw, abs=1e-6)


def test_reset_options_override_hidden_physics(waffles_env):
    env = waffles_env
    env.reset(seed=3, options={"hidden": {"mass": 0.4, "crush_n": 30.0}})
    hp, _ = tasks.sample_task("waffles", 3)
    assert (env.hidden.mass, env.hidden.crush_n) == (0.4, 30.0)
    assert (env.hidden.friction, env.hidden.softness) == (hp.friction, hp.softness)
    assert env.model.body_mass[env.scene.object_body] == pytest.approx(0.4)


# ----------------------------------------------------------------------------- outcomes


def test_untouched_object_is_level_0_clean(waffles_env):
    env = waffles_env
    env.reset(seed=101)
    for _ in range(10):
        env.step(np.array([0, 0, 0, 0, 0, 0, 0.08], np.float32))
    o = env.outcome()
    assert (o.level, o.success, o.grasp_label, o.touched, o.placed) == (0, False, "clean", False, False)
    assert o.to_dict()["damage_time"] is None
    json.dumps(o.to_dict())


def test_held_is_level_1_and_lifted_is_level_2(waffles_env):
    """Grasp and hold on the table (level 1: held, not lifted: labelled under-grasp), then lift
    and hold in the air above the start (level 2: lifted, not placed)."""
    env = waffles_env
    env.reset(seed=101)
    ex = ScriptedExpert(env, "nominal", seed=101)
    while ex.phase != "post":
        env.step(ex.act())
    hold = np.concatenate([np.zeros(6), [ex.aperture]]).astype(np.float32)
    for _ in range(5):
        env.step(hold)
    o = env.outcome()
    assert o.held_s >= tasks.HOLD_S and not o.lifted
    assert (o.level, o.success, o.grasp_label) == (1, False, "under_grasp")
    while not (ex.phase == "post" and ex.seg_i >= 2):               # settle + lift
        env.step(ex.act())
    for _ in range(5):
        env.step(hold)
    o = env.outcome()
    assert env.data.xpos[env.scene.object_body][2] - env.monitor.z0 > tasks.LIFT_M
    assert (o.level, o.lifted, o.placed, o.grasp_label, o.damaged) == (2, True, False, "clean", False)


def test_a_damaged_object_never_counts_as_placed(waffles_env):
    """The nominal expert plans its grip (~8 N) from the seed's physics, but the monitor judges
    with a crush force of 3 N: the object ends in the box (placed) crushed, so the level is
    capped at 2 and the label is over-grasp; the damage tint is undone at the next reset."""
    env = waffles_env
    env.reset(seed=101)
    ex = ScriptedExpert(env, "nominal", seed=101)
    env.monitor.hidden = dataclasses.replace(env.hidden, crush_n=3.0)
    while not ex.done:
        env.step(ex.act())
    for _ in range(3):
        env.step(np.concatenate([np.zeros(6), [ex.aperture]]).astype(np.float32))
    o = env.outcome()
    assert ex.f_target > 3.0
    assert o.placed and o.lifted and o.damaged and not o.cracked
    assert (o.level, o.success, o.grasp_label) == (2, False, "over_grasp")
    assert 0.0 < o.damage_time < 14.0 and o.pinch_peak_n > 3.0
    tinted = env.model.geom_rgba[env.scene.object_geom].copy()
    assert not np.allclose(tinted, get_task("waffles").object.rgba)
    env.reset(seed=101)
    assert np.allclose(env.model.geom_rgba[env.scene.object_geom], get_task("waffles").object.rgba)


def test_pinch_peak_counts_only_two_finger_squeezes(waffles_env):
    env = waffles_env
    env.reset(seed=3)
    mon = env.monitor
    state = np.zeros((2, schema.N_CONTACT_STATE))
    state[0, 2], state[1, 2] = 300.0, -180.0          # one pad pressed into the table, the other pulled
    mon.tactile_tick(state)
    assert mon.out.pinch_peak_n == 0.0
    state[1, 2] = 0.2                                   # the second pad only grazes (below CONTACT_N)
    mon.tactile_tick(state)
    assert mon.out.pinch_peak_n == 0.0
    state[0, :3], state[1, :3] = (3.0, 0.0, 4.0), (0.0, 0.0, 6.0)    # a squeeze: norms 5 and 6 N
    mon.tactile_tick(state)
    assert mon.out.pinch_peak_n == 0.0                  # ... but the object is not between the pads
    mon.gripping = True                                 # (both sensing faces on the object: privileged)
    mon.tactile_tick(state)
    assert mon.out.pinch_peak_n == pytest.approx(5.5)
    state[0, 2] = 300.0
    state[1, 2] = -1.0
    mon.tactile_tick(state)                             # a later one-pad press leaves the peak alone
    assert mon.out.pinch_peak_n == pytest.approx(5.5)


def test_fingertips_pushed_into_the_box_read_no_pad_force(waffles_env):
    """A policy that pushes the closed fingertips down into the box (seed 101) drives the pads'
    tip ends ~10 mm into it with a few hundred N.  The tip end is the pad's housing, not its
    sensing face: the tactile resultant stays ~0 and never goes negative (it read fz = -44 N
    on one pad and |f| ~ 300 N when every pad-box contact was summed)."""
    env = waffles_env
    env.reset(seed=101)
    above = np.r_[env.privileged()["object_pos"][:2], 0.12]
    aperture = 0.03                                        # well inside the 55 mm wide box
    readings, pushed, gripped = [], [], []

    def step_to(target):
        d = np.clip(target - env.executor.target_pos, -0.05, 0.05)
        env.step(np.r_[d, 0, 0, 0, aperture].astype(np.float32))
        readings.append(env.tactile_last.state.copy())
        pushed.append(tasks.pad_object_forces(env.scene, env.data, face_only=False))
        gripped.append(tasks.pad_object_forces(env.scene, env.data))

    for _ in range(10):
        step_to(above)
    for _ in range(7):
        step_to(np.r_[above[:2], 0.02])                    # TCP target 20 mm above the table
    state, pushed = np.array(readings), np.array(pushed)   # (T, 2, 11), (T, 2)
    assert pushed.max() > 100.0                            # the tips really are pressed in
    assert np.all(state[:, :, 2] >= 0.0), state[:, :, 2].min()
    assert np.abs(state[:, :, :6]).max() < 1.0, np.abs(state[:, :, :3]).max()
    # the task monitor's grip forces use the same face rule: touched, but neither held nor crushed
    assert np.max(gripped) < tasks.CONTACT_N, np.max(gripped)
    out = env.monitor.out
    assert out.touched and out.held_s == 0.0 and not out.damaged


def test_the_monitors_plain_python_pad_forces_follow_the_tactile_sensing_face_rule(waffles_env):
    """The 125 Hz task monitor sums pad-object forces on plain floats (``_pad_object_forces``); along
    an expert grasp and a push of the fingertips into the box, every tick agrees exactly with the
    NumPy rule of :func:`hapticwam.sim.fingertip.on_sensing_face` and ``mj_contactForce``."""
    import mujoco

    from hapticwam.sim.fingertip import on_sensing_face
    env = waffles_env
    s = env.scene

    def reference(data):
        face, every = np.zeros(2), np.zeros(2)
        g = data.contact.geom
        f6 = np.zeros(6)
        for k in range(2):
            pad = s.pad_geoms[k]
            hit = np.flatnonzero(((g[:, 0] == s.object_geom) & (g[:, 1] == pad))
                                 | ((g[:, 1] == s.object_geom) & (g[:, 0] == pad)))
            for i, sensed in zip(hit, on_sensing_face(data, hit, pad, s.pad_sites[k])):
                mujoco.mj_contactForce(s.model, data, int(i), f6)
                every[k] += f6[0]
                face[k] += f6[0] if sensed else 0.0
        return face, every

    env.reset(seed=101)
    ex = ScriptedExpert(env, "nominal", seed=101)
    seen_face = seen_side = 0
    for _ in range(90):                                     # approach, close, lift
        env.step(ex.act())
        face, every = tasks.pad_object_contact_forces(s, env.data)
        ref_face, ref_every = reference(env.data)
        assert np.array_equal(face, ref_face) and np.array_equal(every, ref_every)
        seen_face += bool(face.min() > tasks.CONTACT_N)
    env.reset(seed=101)                                     # the tips pushed into the box: side contacts
    above = np.r_[env.privileged()["object_pos"][:2], 0.12]
    for target in [above] * 10 + [np.r_[above[:2], 0.02]] * 7:
        d = np.clip(target - env.executor.target_pos, -0.05, 0.05)
        env.step(np.r_[d, 0, 0, 0, 0.03].astype(np.float32))
        face, every = tasks.pad_object_contact_forces(s, env.data)
        ref_face, ref_every = reference(env.data)
        assert np.array_equal(face, ref_face) and np.array_equal(every, ref_every)
        seen_side += bool(every.max() > 100.0 and face.max() < tasks.CONTACT_N)
    assert seen_face > 5 and seen_side > 0                  # both branches of the rule were exercised


@pytest.mark.parametrize("task", schema.TASKS)
def test_the_scene_image_does_not_reveal_the_hidden_physics(task):
    """The lightest / most slippery / hardest object and the heaviest / grippiest / softest one, at
    the same start, resting 1 s under the open gripper: the camera sees the same picture (measured:
    identical for waffles and carton; the egg settles differently by one grey level on one pixel)."""
    from hapticwam.sim.env import HOME_APERTURE
    env = make_env(task, SimConfig(render=True))
    hold = np.array([0, 0, 0, 0, 0, 0, HOME_APERTURE], np.float32)
    r = get_task(task).hidden_ranges
    images = []
    try:
        for end in (0, 1):
            h = {k: r[k][end] for k in ("mass", "friction", "softness")}
            h["crush_n"] = h["mass"] * tasks.G / (2 * h["friction"]) * r["crush_ratio"][end]
            env.reset(seed=101, options={"hidden": h})
            for _ in range(10):
                obs, *_ = env.step(hold)
            images.append(obs["rgb"].astype(int))
    finally:
        env.close()
    diff = np.abs(images[0] - images[1])
    assert images[0].std() > 5                               # a real picture of the scene
    assert diff.max() <= 1 and int(diff.any(-1).sum()) <= 2, (diff.max(), int(diff.any(-1).sum()))
