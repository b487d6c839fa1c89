"""Tactile fingertip: pad construction, native-sensor facts, physics of the readings, 8 Hz path."""
from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest

from hapticwam.data import schema
from hapticwam.sim.fingertip import SKIN_GROUP, TactileClock, add_tactile_pad, evaluate_sensors, pad_contact_wrench
from hapticwam.sim.gel import GelRenderer
from hapticwam.sim.tactile import TactileSensor
from hapticwam.sim.tactile_testrig import make_squeeze_rig

GRID = (48, 36)
DT = 0.002
TICK_STEPS = 62          # ~1/8 s of 2 ms steps


def settle(rig, seconds: float = 0.5) -> None:
    rig.step(int(round(seconds / DT)))


def read_now(rig, sensor: TactileSensor, render_gel: bool = False):
    evaluate_sensors(rig.model, rig.data)
    return sensor.read(rig.model, rig.data, render_gel=render_gel)


# ----------------------------------------------------------------------------- construction


def test_add_tactile_pad_builds_named_elements_on_the_face():
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="finger", pos=[0.1, 0.0, 0.3])
    body.add_joint(name="slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0])
    quat = np.array([np.cos(0.3), np.sin(0.3), 0.0, 0.0])          # pad tilted about x
    add_tactile_pad(spec, body, "tip", pos=[0.0, 0.01, 0.02], quat=quat, grid=(8, 6))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    pad, skin = model.geom("tip_pad"), model.geom("tip_skin")
    site, sensor = model.site("tip_face"), model.sensor("tip_tactile")
    assert sensor.type[0] == mujoco.mjtSensor.mjSENS_TACTILE
    assert model.sensor_needstage[sensor.id] == mujoco.mjtStage.mjSTAGE_VEL
    assert model.sensor_dim[sensor.id] == 3 * 8 * 6
    assert np.allclose(model.geom_size[pad.id][:2], [0.018, 0.0135])
    assert pad.condim[0] == 4 and np.allclose(pad.solref, [0.004, 1.0])
    assert skin.contype[0] == 0 and skin.conaffinity[0] == 0 and skin.group[0] == SKIN_GROUP
    assert skin.bodyid[0] == pad.bodyid[0] == site.bodyid[0]

    # the pad box's outer face is the face site's plane
    rot = data.site_xmat[site.id].reshape(3, 3)
    pad_centre_in_face = rot.T @ (data.geom_xpos[pad.id] - data.site_xpos[site.id])
    assert np.allclose(pad_centre_in_face, [0, 0, -0.002], atol=1e-9)
    # taxels: native mesh vertices, mapped to world by the skin geom, lie on the face at the
    # cell centres, in the order ix * H + iy
    mesh = model.mesh("tip_skin")
    verts = model.mesh_vert[mesh.vertadr[0]:mesh.vertadr[0] + mesh.vertnum[0]]
    world = data.geom_xpos[skin.id] + verts @ data.geom_xmat[skin.id].reshape(3, 3).T
    local = (world - data.site_xpos[site.id]) @ rot                       # [48, 3] pad frame
    ix, iy = np.divmod(np.arange(48), 6)
    assert np.allclose(local[:, 2], 0.0, atol=1e-9)
    assert np.allclose(local[:, 0], -0.018 + (ix + 0.5) * 0.036 / 8, atol=1e-7)
    assert np.allclose(local[:, 1], -0.0135 + (iy + 0.5) * 0.027 / 6, atol=1e-7)


def test_sensor_rejects_a_grid_that_does_not_match_the_pads():
    rig = make_squeeze_rig(grid=(8, 6))
    with pytest.raises(ValueError, match="left"):
        TactileSensor(rig.model, grid=GRID)
    with pytest.raises(ValueError, match="thumb_tactile"):
        TactileSensor(rig.model, pad_names=("thumb",), grid=(8, 6))


def test_native_speed_channels_are_world_axis_projections():
    """Pins the MuJoCo 4.0.1 behaviour that makes the sensor derive sliding from kinematics.

    The left pad's axes are x = world z, y = world x, z = world y; the native speed
    channels report |v . world x| and |v . world y| (so a slide along pad x is invisible
    and motion along the pad normal shows up).
    """
    rig = make_squeeze_rig(object="box", sensors_disabled=False)
    settle(rig, 0.3)
    m, d = rig.model, rig.data
    sensor = TactileSensor(m)
    seen = {}
    for name, v in (("pad_x", [0, 0, 0.1]), ("pad_y", [0.1, 0, 0]), ("pad_z", [0, 0.1, 0])):
        d.qvel[:] = 0.0
        d.qvel[0:3] = v
        mujoco.mj_forward(m, d)
        raw = sensor.native(d, 0)
        on = raw[0] > 0
        seen[name] = (raw[1][on].mean(), raw[2][on].mean())
    assert np.allclose(seen["pad_x"], [0.0, 0.0], atol=1e-6)
    assert np.allclose(seen["pad_y"], [0.1, 0.0], atol=1e-6)
    assert np.allclose(seen["pad_z"], [0.0, 0.1], atol=1e-6)


# ----------------------------------------------------------------------------- physics


@pytest.mark.parametrize("obj", ["box", "ellipsoid", "cylinder"])
def test_static_squeeze_gives_the_actuator_force(obj):
    force, mass = 12.0, 0.1
    rig = make_squeeze_rig(object=obj, force=force, object_mass=mass)
    settle(rig)
    sensor = TactileSensor(rig.model)
    r = read_now(rig, sensor)
    fz = r.state[:, 2]
    assert np.all(np.abs(fz - force) < 0.1 * force), fz
    # the pads carry the weight by friction: pad x is world up, the pad pushes the object up
    assert abs(r.state[:, 0].sum() - mass * 9.81) < 0.05 * mass * 9.81
    assert np.all(r.state[:, 10] > 0) and np.all(r.state[:, 6] > 0)
    for f in range(2):
        on = r.fields[f, 2] > 0
        # the gel is dragged down (pad -x) by the weight it carries
        assert r.fields[f, 0][on].mean() < 0
        assert np.all(r.fields[f, 7] >= 0)
    # the box's 16 x 16 mm face is the contact patch
    if obj == "box":
        assert r.state[0, 6] == pytest.approx(0.016 * 0.016, rel=0.15)


def test_resultant_is_exact_and_the_taxel_field_sums_to_it_within_the_noise_band():
    rig = make_squeeze_rig(object="ellipsoid", force=15.0)
    settle(rig)
    m, d = rig.model, rig.data
    evaluate_sensors(m, d)
    exact = pad_contact_wrench(m, d, m.geom("left_pad").id, m.site("left_face").id).wrench
    clean = TactileSensor(m, noise_std=0.0, bias=0.0).read(m, d)
    noisy = TactileSensor(m, noise_std=0.03, bias=0.05, seed=3).read(m, d)
    for r in (clean, noisy):
        np.testing.assert_allclose(r.state[0, :6], exact, rtol=1e-6, atol=1e-9)   # no noise
    np.testing.assert_allclose(clean.fields[0, 5:8].sum(axis=(1, 2)), exact[:3], rtol=1e-4, atol=1e-5)
    sums = noisy.fields[:, 7].sum(axis=(1, 2))
    assert np.all(np.abs(sums / noisy.state[:, 2] - 1.0) < 0.05), sums
    # ... yet per taxel the field really is uncalibrated: gain error and noise of ~5.8 %
    on = clean.fields[0, 7] > 1e-3 * clean.fields[0, 7].max()
    rel = noisy.fields[0, 7][on] / clean.fields[0, 7][on] - 1.0
    assert 0.035 < rel.std() < 0.085
    # depth-proportional: the pressure peaks where the indentation does
    assert np.argmax(clean.fields[0, 7]) == np.argmax(clean.fields[0, 2])


@pytest.mark.parametrize("obj", ["box", "ellipsoid"])
def test_centre_of_pressure_follows_the_contact(obj):
    cops = []
    for offset in ((0.0, 0.0), (0.005, 0.003)):
        rig = make_squeeze_rig(object=obj, object_offset=offset)
        settle(rig)
        sensor = TactileSensor(rig.model)
        r = read_now(rig, sensor)
        cops.append(r.state[:, 7:9].copy())
        # the depth field sits where the CoP is (grid orientation: rows y, columns x)
        for f in range(2):
            w = r.fields[f, 2] / r.fields[f, 2].sum()
            centroid = [(w * sensor.taxel_x).sum(), (w * sensor.taxel_y).sum()]
            assert np.allclose(centroid, r.state[f, 7:9], atol=1e-3)
    shift = cops[1] - cops[0]
    # left pad y = world +x, right pad y = world -x: the same object move reads mirrored in y
    assert np.allclose(shift[:, 0], 0.005, atol=1.5e-3), shift
    assert np.allclose(shift[:, 1], [0.003, -0.003], atol=1.5e-3), shift


def test_slip_rises_when_the_object_slides_and_stays_low_in_a_static_hold():
    rig = make_squeeze_rig(object="box", force=10.0, driven=True)
    m, d = rig.model, rig.data
    drive = m.actuator("object_drive").id
    sensor = TactileSensor(m)
    settle(rig, 0.6)
    read_now(rig, sensor)
    rig.step(TICK_STEPS)
    hold = read_now(rig, sensor)
    assert np.all(hold.state[:, 9] < 0.1), hold.state[:, 9]
    z0 = rig.object_pos()[2]
    d.ctrl[drive] = -0.02                          # slide down (pad -x) at 20 mm/s
    rig.step(TICK_STEPS)
    slide = read_now(rig, sensor)
    moved_mm = (rig.object_pos()[2] - z0) * 1e3
    assert moved_mm < -1.0
    assert np.all(slide.state[:, 2] > 0)           # still in contact
    assert np.all(slide.state[:, 9] > 0.5), slide.state[:, 9]
    for f in range(2):
        on = slide.fields[f, 2] > 0
        shear_x = slide.fields[f, 3][on].mean()
        assert shear_x == pytest.approx(moved_mm, rel=0.1)
        assert abs(slide.fields[f, 4][on].mean()) < 0.1 * abs(shear_x)
    # stop: the slip decays (peak-hold halves per tick) and the hold reads low again
    d.ctrl[drive] = 0.0
    scores = []
    for _ in range(5):
        rig.step(TICK_STEPS)
        scores.append(read_now(rig, sensor).state[:, 9].max())
    assert scores[-1] < 0.1 and scores[0] < slide.state[:, 9].max()


def _pad_with_pushed_boxes(pushes: dict) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """A pad welded to the world (pad frame = world frame: face at z = 0, 4 mm thick below
    it, +x end at x = 18 mm) and small boxes on slide joints pushed onto it, no gravity.

    ``pushes`` maps ``"face"`` (box on the face, pushed along -z), ``"back"`` (under the
    pad, pushed along +z) and ``"end"`` (against the +x end face, mid-thickness, pushed
    along -x) to the push in N.
    """
    spec = mujoco.MjSpec()
    spec.option.timestep = DT
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.gravity = [0.0, 0.0, 0.0]
    add_tactile_pad(spec, spec.worldbody, "left", pos=[0, 0, 0], quat=[1, 0, 0, 0], grid=(8, 6))
    add_tactile_pad(spec, spec.worldbody, "right", pos=[0, 0.2, 0], quat=[1, 0, 0, 0], grid=(8, 6))
    layout = {   # centre, half size, push direction (= slide axis)
        "face": ([-0.008, 0.0, 0.005 + 1e-4], [0.005, 0.005, 0.005], [0, 0, -1]),
        "back": ([0.0, 0.0, -0.004 - 0.005 - 1e-4], [0.005, 0.005, 0.005], [0, 0, 1]),
        "end": ([0.018 + 0.005 + 1e-4, 0.0, -0.002], [0.005, 0.005, 0.0015], [-1, 0, 0]),
    }
    for name in pushes:
        pos, half, axis = layout[name]
        body = spec.worldbody.add_body(name=name, pos=pos)
        body.add_joint(name=f"{name}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=half, mass=0.05, condim=4,
                      solref=[0.004, 1.0])
    model = spec.compile()
    data = mujoco.MjData(model)
    for name, force in pushes.items():
        data.xfrc_applied[model.body(name).id, :3] = force * np.asarray(layout[name][2], float)
    mujoco.mj_step(model, data, nstep=250)
    evaluate_sensors(model, data)
    return model, data


def test_only_the_sensing_face_counts_back_and_end_contacts_do_not():
    """A press on the face reads its force; the pad's back and its end face are the rigid
    housing, not the gel: contacts there neither add to nor subtract from the reading (they
    used to: a push on the back read as a negative normal force)."""
    model, data = _pad_with_pushed_boxes({"face": 4.0, "back": 12.0, "end": 12.0})
    sensor = TactileSensor(model, grid=(8, 6), noise_std=0.0, bias=0.0)
    r = sensor.read(model, data)
    st = r.state[0]
    assert st[2] == pytest.approx(4.0, rel=0.02), st[:3]           # the face press, positive
    assert np.all(r.state[:, 2] >= 0.0)
    np.testing.assert_allclose(st[[0, 1]], 0.0, atol=0.05)        # no end-face push in fx
    np.testing.assert_allclose(st[7:9], [-0.008, 0.0], atol=1.5e-3)  # CoP under the face box
    assert r.fields[0, 7].sum() == pytest.approx(st[2], rel=1e-4)
    assert np.all(r.fields[0, 7] >= 0.0)
    pw = pad_contact_wrench(model, data, model.geom("left_pad").id, model.site("left_face").id)
    np.testing.assert_allclose(pw.wrench, st[:6], rtol=1e-5, atol=1e-6)
    assert set(pw.bodies) == {model.body("face").id}
    # back and end alone: out of contact, not a negative force
    model, data = _pad_with_pushed_boxes({"back": 12.0, "end": 12.0})
    r = TactileSensor(model, grid=(8, 6), noise_std=0.0, bias=0.0).read(model, data)
    assert data.ncon > 0
    assert not np.any(r.fields) and np.all(np.isnan(r.state[:, 7:9]))
    pw = pad_contact_wrench(model, data, model.geom("left_pad").id, model.site("left_face").id)
    assert not np.any(pw.wrench) and not pw.bodies


def test_no_contact_gives_zero_fields_and_undefined_cop():
    rig = make_squeeze_rig(object="ellipsoid")
    rig.data.ctrl[list(rig.actuators)] = -0.02     # open the fingers: the object falls freely
    rig.step(20)
    r = read_now(rig, TactileSensor(rig.model), render_gel=True)
    assert not np.any(r.fields)
    assert np.all(np.isnan(r.state[:, 7:9]))
    others = np.delete(r.state, [7, 8], axis=1)
    assert np.all(others == 0)
    assert r.gel.shape == (2, 36, 48, 3) and r.gel.dtype == np.uint8


# ----------------------------------------------------------------------------- 8 Hz path


def test_clock_ticks_at_8_hz():
    clock = TactileClock()
    ticks = [k for k in range(1, 500) if clock.due(k * DT)]
    assert len(ticks) == 8
    assert np.allclose(np.diff(ticks) * DT, 0.125, atol=DT)


def test_disabled_sensor_path_reads_exactly_like_always_on_sensors():
    lazy = make_squeeze_rig(object="ellipsoid", sensors_disabled=True, driven=True)
    eager = make_squeeze_rig(object="ellipsoid", sensors_disabled=False, driven=True)
    s_lazy, s_eager = TactileSensor(lazy.model, seed=7), TactileSensor(eager.model, seed=7)
    c_lazy, c_eager = TactileClock(), TactileClock()
    drive = lazy.model.actuator("object_drive").id
    n_ticks = 0
    for k in range(450):
        if k == 250:                               # slide for the last part
            lazy.data.ctrl[drive] = eager.data.ctrl[drive] = -0.01
        ticked = c_lazy.step(lazy.model, lazy.data)
        mujoco.mj_step(eager.model, eager.data)
        assert ticked == c_eager.due(eager.data.time)
        if not ticked:
            assert not np.any(lazy.data.sensordata)   # really switched off between ticks
            continue
        n_ticks += 1
        a = s_lazy.read(lazy.model, lazy.data, render_gel=True)
        b = s_eager.read(eager.model, eager.data, render_gel=True)
        np.testing.assert_array_equal(a.fields, b.fields)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.gel, b.gel)
        lazy.data.sensordata[:] = 0.0
    assert n_ticks == 8
    assert lazy.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_SENSOR


def test_reset_and_seed_make_readings_reproducible():
    rig = make_squeeze_rig(object="cylinder")
    settle(rig)
    evaluate_sensors(rig.model, rig.data)
    s1, s2 = TactileSensor(rig.model, seed=5), TactileSensor(rig.model, seed=5)
    a, b = s1.read(rig.model, rig.data), s2.read(rig.model, rig.data)
    np.testing.assert_array_equal(a.fields, b.fields)
    s1.reset()
    np.testing.assert_array_equal(s1.read(rig.model, rig.data).fields, a.fields)
    other = TactileSensor(rig.model, seed=6).read(rig.model, rig.data)
    assert not np.array_equal(other.fields[:, 7], a.fields[:, 7])
    # an episode seed reseeds the noise, not the sensor's fixed gain pattern
    s1.reset(seed=11)
    s2.reset(seed=11)
    e1, e2 = s1.read(rig.model, rig.data), s2.read(rig.model, rig.data)
    np.testing.assert_array_equal(e1.fields, e2.fields)
    assert not np.array_equal(e1.fields[:, 7], a.fields[:, 7])
    np.testing.assert_array_equal(s1.gain, TactileSensor(rig.model, seed=5).gain)


# ----------------------------------------------------------------------------- gel image


def test_gel_image_shades_the_dent_and_moves_the_markers():
    renderer = GelRenderer(GRID)
    h, w = GRID[1], GRID[0]
    flat = renderer.render(np.zeros((h, w), np.float32))
    assert flat.shape == (h, w, 3) and flat.dtype == np.uint8
    yy, xx = np.mgrid[0:h, 0:w]
    dent = np.maximum(0.0, 0.3 - 0.01 * ((xx - 24) ** 2 + (yy - 18) ** 2)).astype(np.float32)
    img = renderer.render(dent)
    diff = np.abs(img.astype(int) - flat.astype(int)).sum(axis=2)
    assert diff[dent > 0].mean() > 10 * max(diff[dent == 0].mean(), 0.1)
    # opposite slopes are lit by different lights: the colour balance differs left/right
    left, right = img[18, 20].astype(int), img[18, 28].astype(int)
    assert np.abs(left - right).max() > 10
    # a uniform shift of 1.5 mm (half a marker pitch) moves dots onto the gaps
    shift = np.zeros((2, h, w), np.float32)
    shift[0] = 1.5
    moved = renderer.render(np.zeros((h, w), np.float32), shift)
    assert np.abs(moved.astype(int) - flat.astype(int)).max() > 40
    t = []
    for _ in range(30):
        t0 = time.perf_counter()
        renderer.render(dent, shift)
        t.append(time.perf_counter() - t0)
    assert np.median(t) < 2e-3            # ~0.2 ms measured; generous bound for busy CI


def test_sensor_gel_output_differs_in_contact():
    rig = make_squeeze_rig(object="ellipsoid", force=20.0, object_mass=0.05)
    settle(rig)
    r = read_now(rig, TactileSensor(rig.model), render_gel=True)
    rest = GelRenderer(GRID).render(np.zeros((36, 48), np.float32))
    assert r.gel.shape == (2, 36, 48, 3)
    assert np.abs(r.gel[0].astype(int) - rest.astype(int)).max() > 20


# ----------------------------------------------------------------------------- full grid


def test_full_grid_shapes_and_agreement_with_the_default_grid():
    full = schema.TACTILE_GRIDS["full"]
    rig = make_squeeze_rig(grid=full, object="box")
    settle(rig, 0.3)
    r = read_now(rig, TactileSensor(rig.model, grid=full), render_gel=True)
    w, h = full
    assert r.fields.shape == (2, schema.N_MECH, h, w) and r.fields.dtype == np.float32
    assert r.state.shape == (2, schema.N_CONTACT_STATE) and r.state.dtype == np.float32
    assert r.gel.shape == (2, h, w, 3) and r.gel.dtype == np.uint8
    small = make_squeeze_rig(grid=GRID, object="box")
    settle(small, 0.3)
    s = read_now(small, TactileSensor(small.model))
    np.testing.assert_allclose(r.state[:, :6], s.state[:, :6], rtol=1e-3, atol=1e-6)
    assert r.state[0, 6] == pytest.approx(s.state[0, 6], rel=0.1)      # same contact area
    assert r.fields[0, 7].sum() == pytest.approx(s.fields[0, 7].sum(), rel=0.05)


def test_shear_tracks_material_points_of_a_twisting_object():
    """The affine sliding map equals brute-force tracking of object points between reads."""
    rig = make_squeeze_rig(object="ellipsoid", force=8.0)
    m, d = rig.model, rig.data
    sensor = TactileSensor(m)
    settle(rig, 0.4)
    read_now(rig, sensor)                                # stores the previous poses
    site = m.site("left_face").id
    c0, r0 = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
    xo0, ro0 = d.xpos[rig.object_body].copy(), d.xmat[rig.object_body].reshape(3, 3).copy()
    d.xfrc_applied[rig.object_body] = [0, 0, -14.0, 0.0, 0.2, 0.0]   # push down + twist about y
    rig.step(8)
    x, y = sensor.taxel_x, sensor.taxel_y
    dx, dy = sensor.sliding_displacement(m, d, 0, rig.object_body, x, y, dt=0.016)
    rot, c = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
    p = c + x[..., None] * rot[:, 0] + y[..., None] * rot[:, 1]             # [H, W, 3]
    q = (p - d.xpos[rig.object_body]) @ d.xmat[rig.object_body].reshape(3, 3)
    before = ((xo0 + q @ ro0.T) - c0) @ r0
    expect_x, expect_y = x - before[..., 0], y - before[..., 1]
    assert np.abs(expect_x).max() > 1e-3 and np.ptp(expect_y) > 1e-3   # slid and twisted
    np.testing.assert_allclose(dx, expect_x, atol=1e-9)
    np.testing.assert_allclose(dy, expect_y, atol=1e-9)
