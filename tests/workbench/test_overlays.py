import ast
from pathlib import Path

import mujoco
import numpy as np
import pytest

from hapticwam.data.schema import CONTACT_STATE, N_MECH, PAD_SIZE
from workbench import overlay_geometry as og
from workbench.demo import demo_model, pad_poses, squeeze
from workbench.overlays import (
    FORCE_SCALE,
    TORQUE_SCALE,
    ChunkPolylines,
    CopMarker,
    ForceArrows,
    ImagePanel,
    PadHeatmap,
    SlipIndicator,
    TactileOverlay,
    WrenchArrow,
    colormap_lut,
)

ROOT = Path(__file__).resolve().parents[2]
RNG = np.random.default_rng(0)


def random_rotation():
    q = RNG.normal(size=4)
    return og.quat_to_mat(q / np.linalg.norm(q))


def instance_tips(handle):
    """World point (0, 0, 1) of each instance of a unit z-aligned batched mesh."""
    r = og.quat_to_mat(handle.batched_wxyzs)
    return handle.batched_positions + np.einsum("nij,nj->ni", r, handle.batched_scales * [0, 0, 1])


# --- pure geometry ---------------------------------------------------------------------

def test_arrow_tip_and_length_follow_the_scale():
    origin, force = np.array([0.1, -0.2, 0.3]), np.array([3.0, -4.0, 12.0])  # |F| = 13 N
    start, end, tip, length = og.arrow_geometry(origin, force, scale=0.005)
    np.testing.assert_allclose(start, origin)
    np.testing.assert_allclose(tip, origin + 0.005 * force, atol=1e-12)
    assert length == pytest.approx(0.065)
    head = np.linalg.norm(tip - end)
    assert head == pytest.approx(min(og.DEFAULT_HEAD_LENGTH, og.HEAD_FRACTION * 0.065))
    np.testing.assert_allclose(np.cross(end - start, force), 0, atol=1e-12)  # shaft along F
    short = og.arrow_geometry(origin, [0, 0, 1.0], scale=0.005)   # 5 mm arrow: head 2 mm
    assert np.linalg.norm(short[2] - short[1]) == pytest.approx(0.002)
    zero = og.arrow_geometry(origin, [0, 0, 0], scale=0.005)
    assert zero[3] == 0.0 and np.allclose(zero[2], origin)


def test_project_puts_the_look_at_point_in_the_middle():
    w, h, fov = 960, 420, 0.6
    pos, look = np.array([0.5, -0.4, 0.3]), np.array([0.0, 0.0, 0.02])
    xy = og.project([look, pos + 2 * (look - pos)], pos, look, fov, (w, h))
    np.testing.assert_allclose(xy, [[w / 2, h / 2]] * 2, atol=1e-9)
    fwd = (look - pos) / np.linalg.norm(look - pos)
    up = np.cross(np.cross(fwd, [0, 0, 1.0]), fwd)
    up /= np.linalg.norm(up)
    top = look + np.linalg.norm(look - pos) * np.tan(fov / 2) * up      # on the upper edge of the view
    np.testing.assert_allclose(og.project(top, pos, look, fov, (w, h)), [[w / 2, 0.0]], atol=1e-6)
    assert np.isnan(og.project(pos - fwd, pos, look, fov, (w, h))).all()  # behind the camera


def test_frame_points_fits_the_points_left_of_the_panel_as_close_as_it_can():
    pts = RNG.uniform([0.2, -0.2, 0.0], [0.4, 0.1, 0.15], size=(40, 3))
    window, fov, border, panel = (1024, 768), 0.6, 40, 340
    pos, look = og.frame_points(pts, (0.3, -0.26, 0.14), fov, window, panel_px=panel, border_px=border)
    d = (pos - look) / np.linalg.norm(pos - look)
    np.testing.assert_allclose(d, np.array([0.3, -0.26, 0.14]) / np.linalg.norm([0.3, -0.26, 0.14]), atol=1e-9)
    xy = og.project(pts, pos, look, fov, window)
    lo, hi = xy.min(0), xy.max(0)
    left, right = lo[0] - border, window[0] - panel - border - hi[0]      # free margins (px)
    top, bottom = lo[1] - border, window[1] - border - hi[1]
    assert min(left, right, top, bottom) >= -1e-6                        # inside the free part ...
    assert min(left, right, top, bottom) < 1.0                           # ... touching it on one side
    assert abs(left - right) < 2.0 and abs(top - bottom) < 2.0           # and centred in it
    closer = look + 0.9 * (pos - look)                  # any closer and some point leaves the free part
    xy_c = og.project(pts, closer, look, fov, window)
    assert (xy_c.min(0) < border).any() or xy_c[:, 0].max() > window[0] - panel - border \
        or xy_c[:, 1].max() > window[1] - border
    far, look_far = og.frame_points(pts, (0.3, -0.26, 0.14), fov, window, min_distance=5.0)
    assert np.linalg.norm(far - look_far) == pytest.approx(5.0)


def test_quaternion_helpers():
    d = RNG.normal(size=(20, 3))
    d = np.concatenate([d / np.linalg.norm(d, axis=1, keepdims=True), [[0, 0, 1], [0, 0, -1]]])
    np.testing.assert_allclose(og.quat_to_mat(og.quat_z_to(d))[:, :, 2], d, atol=1e-12)
    for _ in range(10):
        r = random_rotation()
        np.testing.assert_allclose(og.quat_to_mat(og.mat_to_quat(r)), r, atol=1e-12)


def test_pad_point_to_world_and_pose_forms():
    pos, rot = np.array([0.3, -0.1, 0.2]), random_rotation()
    cop = np.array([0.011, -0.004])
    expected = pos + rot[:, 0] * cop[0] + rot[:, 1] * cop[1]
    np.testing.assert_allclose(og.pad_point_to_world(pos, rot, cop), expected, atol=1e-15)
    np.testing.assert_allclose(og.pad_point_to_world(pos, og.mat_to_quat(rot), cop), expected, atol=1e-12)
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, pos
    p2, r2 = og.as_pose(t)
    np.testing.assert_allclose(p2, pos) and np.testing.assert_allclose(r2, rot)
    assert np.isnan(og.pad_point_to_world(pos, rot, [np.nan, np.nan])).all()
    with pytest.raises(ValueError, match="4x4"):
        og.as_pose(pos)


def test_pad_cell_centres_cover_the_pad():
    c = og.pad_cell_centers((36, 48))
    assert c.shape == (36, 48, 2)
    np.testing.assert_allclose(c[0, 0], [-PAD_SIZE[0] / 2 + 0.036 / 96, -PAD_SIZE[1] / 2 + 0.027 / 72])
    np.testing.assert_allclose(c[-1, -1], -c[0, 0])
    assert c[0, 1, 0] > c[0, 0, 0] and c[1, 0, 1] > c[0, 0, 1]   # columns along x, rows along y


@pytest.mark.parametrize("mesh, volume", [
    (og.box_mesh([0.1, 0.2, 0.3]), 0.048),
    (og.sphere_mesh(1.0, 64, 32), 4 / 3 * np.pi),
    (og.cylinder_mesh(0.5, 1.0, 64), np.pi * 0.25 * 2),
    (og.capsule_mesh(0.5, 1.0, 64, 32), 4 / 3 * np.pi * 0.125 + np.pi * 0.25 * 2),
    (og.cone_mesh(1.0, 2.0, 64), np.pi * 2 / 3),
])
def test_unit_meshes_are_closed_and_outward(mesh, volume):
    v, f = mesh
    assert v.dtype == np.float32 and f.dtype == np.uint32 and f.max() < len(v)
    assert og.mesh_volume(v, f) == pytest.approx(volume, rel=0.005)   # positive: faces wind outward


def test_colorize_and_colours():
    lut = colormap_lut("inferno")
    img = og.colorize(np.array([[0.0, 0.5], [1.0, np.nan]]), lut, 0.0, 1.0)
    np.testing.assert_array_equal(img[0, 0], lut[0])
    np.testing.assert_array_equal(img[1, 0], lut[-1])
    np.testing.assert_array_equal(img[1, 1], lut[0])
    np.testing.assert_array_equal(og.to_uint8_colors((1.0, 0.0, 0.5), 2), [[255, 0, 128]] * 2)
    with pytest.raises(ValueError, match="colors"):
        og.to_uint8_colors(np.zeros((3, 3)), 2)


def test_contact_forces_balance_the_pinch():
    model = demo_model()
    data = mujoco.MjData(model)
    squeeze(model, data, closing=0.05, seconds=0.5)
    pads = {model.geom("pad_left_box").id, model.geom("pad_right_box").id}
    points, forces = og.contact_forces(model, data, pads)
    assert points.shape == forces.shape == (2, 3)
    np.testing.assert_allclose(forces.sum(0), 0, atol=0.5)             # equal and opposite
    pinch = np.abs(data.actuator_force).mean()
    assert np.linalg.norm(forces, axis=1) == pytest.approx([pinch, pinch], rel=0.05)
    assert pinch > 5.0


# --- overlays on a server --------------------------------------------------------------

def test_force_arrows_draw_scaled_and_hide_zero(server):
    arrows = ForceArrows(server, "/overlays/contacts/forces")
    origins = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], float)
    forces = np.array([[0, 0, 10.0], [0, 0, 0], [3, 4, 0], [np.nan, 0, 1]])
    colors = np.array([[255, 0, 255], [0, 0, 0], [0, 255, 0], [1, 2, 3]], np.uint8)
    g = arrows.set(origins, forces, colors)
    assert arrows.count == 2                       # zero-length and NaN rows hidden
    np.testing.assert_allclose(g.length, [10 * FORCE_SCALE, 5 * FORCE_SCALE])
    shaft, head = arrows.shaft, arrows.head
    assert server.scene.get_handle_by_name("/overlays/contacts/forces/shaft") is shaft
    np.testing.assert_allclose(shaft.batched_positions, origins[[0, 2]], atol=1e-7)
    np.testing.assert_allclose(instance_tips(head), origins[[0, 2]] + FORCE_SCALE * forces[[0, 2]], atol=1e-6)
    np.testing.assert_allclose(instance_tips(shaft), head.batched_positions, atol=1e-6)  # shaft meets head
    np.testing.assert_allclose(shaft.batched_scales[:, 0], arrows.shaft_radius, rtol=1e-6)
    np.testing.assert_array_equal(head.batched_colors, colors[[0, 2]])
    assert shaft.visible and head.visible
    g2 = arrows.set(origins[:1], forces[:1], scale=0.02)           # per-call scale
    np.testing.assert_allclose(g2.head_tip, [[0, 0, 0.2]])
    np.testing.assert_allclose(instance_tips(head), [[0, 0, 0.2]], atol=1e-6)
    arrows.set(origins, np.zeros((4, 3)))
    assert not shaft.visible and not head.visible and arrows.count == 0


def test_cop_marker_at_pad_cop_and_hidden_when_nan(server):
    marker = CopMarker(server, "/overlays/pads/0/cop")
    pos, rot = np.array([0.2, 0.05, 0.1]), random_rotation()
    assert marker.set_from_pad(pos, rot, (0.01, -0.005))
    np.testing.assert_allclose(marker.handle.position, pos + rot @ [0.01, -0.005, 0], atol=1e-9)
    assert marker.handle.visible
    assert not marker.set_from_pad(pos, rot, (np.nan, np.nan))
    assert not marker.handle.visible
    assert marker.set(np.array([0.0, 0.0, 0.5])) and marker.handle.visible


def test_pad_heatmap_pose_and_pixels(server):
    heat = PadHeatmap(server, "/overlays/pads/1")
    pos, rot = np.array([0.0, -0.02, 0.03]), random_rotation()
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, pos
    heat.set_pose(t)
    np.testing.assert_allclose(heat.frame.position, pos)
    np.testing.assert_allclose(og.quat_to_mat(heat.frame.wxyz), rot, atol=1e-9)
    assert heat.image.render_width == pytest.approx(0.036) and heat.image.render_height == pytest.approx(0.027)
    field = np.zeros((36, 48))
    field[5, 40] = 2.0
    rgb = heat.set(field)                                   # vmax defaults to the field max
    assert rgb.shape == (36, 48, 3)
    np.testing.assert_array_equal(rgb[5, 40], heat.lut[-1])
    np.testing.assert_array_equal(rgb[0, 0], heat.lut[0])
    assert heat.frame.visible
    mask = heat.set(field > 0)
    np.testing.assert_array_equal(mask[5, 40], heat.mask_colors[1])
    np.testing.assert_array_equal(mask[0, 0], heat.mask_colors[0])
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        heat.set(np.zeros(5))


def test_slip_indicator_colours(server):
    slip = SlipIndicator(server)
    n = slip.set(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0]]), np.array([0.0, 1.0, 0.5]))
    assert n == 2
    np.testing.assert_array_equal(slip.handle.batched_colors, [[0, 200, 0], [255, 0, 0]])
    np.testing.assert_allclose(slip.handle.batched_scales, [slip.radius, 2 * slip.radius], rtol=1e-6)
    assert slip.set(np.zeros((0, 3)), np.zeros(0)) == 0 and not slip.handle.visible


def test_wrench_arrow_scales(server):
    wrench = WrenchArrow(server)
    wrist = np.array([0.3, 0.0, 0.4])
    g = wrench.set(wrist, np.array([0.0, 0.0, -20.0, 0.0, 1.5, 0.0]))
    np.testing.assert_allclose(g.head_tip, [wrist + [0, 0, -20 * FORCE_SCALE], wrist + [0, 1.5 * TORQUE_SCALE, 0]])
    np.testing.assert_allclose(g.length, [0.1, 0.15])
    np.testing.assert_array_equal(wrench.arrows.head.batched_colors, wrench.palette)


def test_chunk_polylines(server):
    chunks = RNG.normal(size=(4, 16, 3))
    lines = ChunkPolylines(server)
    lines.set(chunks, chosen=2, vetoed=[True, False, False, True], close_step=[5, 0, 0, 20])
    assert lines.candidates.points.shape == (3 * 15, 2, 3)
    np.testing.assert_allclose(lines.chosen.points[:, 0], chunks[2, :-1], atol=1e-6)
    np.testing.assert_allclose(lines.chosen.points[:, 1], chunks[2, 1:], atol=1e-6)
    np.testing.assert_allclose(lines.vetoed.batched_positions, chunks[[0, 3], [5, 15]], atol=1e-6)
    assert lines.vetoed.visible and lines.chosen.visible
    lines.set(chunks[:1], chosen=0)
    assert not lines.candidates.visible and not lines.vetoed.visible and lines.chosen.visible
    same = np.concatenate([chunks[:2], chunks[1:2] + 5e-4])         # candidate 2 within 1 mm of the chosen 1
    lines.set(same, chosen=1)
    assert lines.candidates.points.shape == (15, 2, 3)                # only candidate 0 drawn beside it
    np.testing.assert_allclose(lines.candidates.points[:, 0], chunks[0, :-1], atol=1e-6)


def test_image_panels(server):
    gui = ImagePanel(server, "gel")
    gels = [np.full((36, 48, 3), 0.5), np.zeros((36, 48, 3), np.uint8)]
    rgb = gui.set(gels)
    assert rgb.shape == (36, 98, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0, 0] == 128 and (rgb[:, 48:50] == 255).all() and rgb[0, 50, 0] == 0
    scene = ImagePanel(server, "rgb camera", where="scene", render_width=0.2)
    out = scene.set(np.zeros((32, 64, 3), np.uint8))
    assert out.shape == (32, 64, 3)
    assert scene.handle.render_height == pytest.approx(0.1)
    assert server.scene.get_handle_by_name("/overlays/images/rgb_camera") is scene.handle


def test_tactile_overlay_reads_the_schema_state(server):
    model = demo_model()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    poses = pad_poses(model, data)
    state = np.zeros((2, len(CONTACT_STATE)))
    state[0, :3] = (0.0, 0.0, 8.0)                    # 8 N along the pad normal
    state[0, 7:9] = (0.004, -0.002)
    state[0, 9] = 1.0                                 # slipping
    state[1, 7:9] = np.nan                            # finger 1: no contact
    fields = np.zeros((2, N_MECH, 36, 48), np.float16)
    overlay = TactileOverlay(server)
    overlay.set(poses, state, fields)
    (p0, r0), (p1, r1) = poses
    np.testing.assert_allclose(overlay.cops[0].handle.position, p0 + r0 @ [0.004, -0.002, 0], atol=1e-9)
    assert overlay.cops[0].handle.visible and not overlay.cops[1].handle.visible
    assert overlay.forces.count == 1                  # finger 1 has zero force
    np.testing.assert_allclose(overlay.forces.geometry.head_tip[0],
                               overlay.cops[0].position + r0[:, 2] * 8.0 * FORCE_SCALE, atol=1e-9)
    np.testing.assert_array_equal(overlay.slip.colors, [[255, 0, 0], [0, 200, 0]])
    assert overlay.heatmaps[1].frame.visible


def test_library_never_imports_ui_packages():
    """hapticwam/ and the viewer-free geometry module import neither viser nor ipywidgets."""
    files = list((ROOT / "hapticwam").rglob("*.py")) + [ROOT / "workbench" / "overlay_geometry.py"]
    offenders = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(ROOT)}: {n}" for n in names
                          if n.split(".")[0] in ("viser", "ipywidgets")]
    assert offenders == []
