import mujoco
import numpy as np
import pytest

from workbench.demo import demo_model, squeeze
from workbench.overlay_geometry import mesh_volume, quat_to_mat
from workbench.viser_scene import MujocoViserScene, geom_mesh, geom_rgba

EXPECTED_NODES = {
    "/world/world/table", "/world/crate/crate_box", "/world/egg/egg_shell",
    "/world/pad_left/pad_left_box", "/world/pad_right/pad_right_box",
    "/world/arm_link/arm_capsule", "/world/arm_link/arm_cylinder", "/world/arm_link/arm_tip",
    "/world/tetra_body/geom10",
}
SKINS = ("/world/pad_left/pad_left_skin", "/world/pad_right/pad_right_skin")


@pytest.fixture
def model():
    return demo_model()


def test_one_node_per_visible_geom_hidden_groups_skipped(server, model):
    scene = MujocoViserScene(server, model)
    names = {scene.node_name(g) for g in scene.geom_handles}
    assert names == EXPECTED_NODES
    for g, h in scene.geom_handles.items():
        assert server.scene.get_handle_by_name(scene.node_name(g)) is h
    for skin in SKINS:
        assert server.scene.get_handle_by_name(skin) is None
    assert set(scene.body_handles) == {0, 1, 2, 3, 4, 5, 6}


def test_hidden_group_drawn_when_requested(server, model):
    scene = MujocoViserScene(server, model, groups=(0, 1, 2, 5))
    names = {scene.node_name(g) for g in scene.geom_handles}
    assert names == EXPECTED_NODES | set(SKINS)
    skin = server.scene.get_handle_by_name(SKINS[0])
    assert skin.color == (0, 255, 0)
    assert skin.opacity == pytest.approx(0.5)


def test_colours_from_geom_or_material(server, model):
    scene = MujocoViserScene(server, model)
    for g, h in scene.geom_handles.items():
        expected = tuple(int(round(c * 255)) for c in geom_rgba(model, g)[:3])
        assert tuple(h.color) == expected
        assert h.opacity is None
    crate = server.scene.get_handle_by_name("/world/crate/crate_box")
    assert tuple(crate.color) == (51, 102, 204)            # geom rgba 0.2 0.4 0.8
    tetra = server.scene.get_handle_by_name("/world/tetra_body/geom10")
    assert tuple(tetra.color) == (229, 153, 26)            # material rgba 0.9 0.6 0.1 (float32 0.9 * 255 = 229.49), not the 0.5 grey geom rgba


def test_geom_meshes_match_sizes(model):
    box = model.geom("crate_box").id
    v, f = geom_mesh(model, box)
    np.testing.assert_allclose(v.max(0), model.geom_size[box], rtol=1e-6)
    assert mesh_volume(v, f) == pytest.approx(8 * np.prod(model.geom_size[box]), rel=1e-5)
    egg = model.geom("egg_shell").id
    a, b, c = model.geom_size[egg]
    assert mesh_volume(*geom_mesh(model, egg)) == pytest.approx(4 / 3 * np.pi * a * b * c, rel=0.04)
    cap = model.geom("arm_capsule").id
    r, h = model.geom_size[cap][:2]
    assert mesh_volume(*geom_mesh(model, cap)) == pytest.approx(4 / 3 * np.pi * r ** 3 + np.pi * r ** 2 * 2 * h, rel=0.04)
    tetra = int(np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_MESH)[0])
    v, f = geom_mesh(model, tetra)
    mid = model.geom_dataid[tetra]
    assert v.shape == (model.mesh_vertnum[mid], 3) and f.shape == (model.mesh_facenum[mid], 3)
    assert mesh_volume(v, f) == pytest.approx(0.05 ** 3 / 6, rel=1e-4)   # MuJoCo keeps the volume


def test_geom_local_pose_composes_to_world_pose(server, model):
    """body node pose (from xpos/xquat) x geom node pose (geom_pos/quat) == geom_xpos/xmat."""
    data = mujoco.MjData(model)
    data.qpos[model.joint("arm_hinge").qposadr[0]] = 0.7
    squeeze(model, data, seconds=0.1)
    scene = MujocoViserScene(server, model)
    scene.update(data)
    for g, h in scene.geom_handles.items():
        body = scene.body_handles[int(model.geom_bodyid[g])]
        rb = quat_to_mat(body.wxyz)
        world_pos = body.position + rb @ h.position
        world_rot = rb @ quat_to_mat(h.wxyz)
        np.testing.assert_allclose(world_pos, data.geom_xpos[g], atol=1e-6)
        np.testing.assert_allclose(world_rot, data.geom_xmat[g].reshape(3, 3), atol=1e-6)


def test_update_moves_body_nodes(server, model):
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    scene = MujocoViserScene(server, model)
    arm = model.body("arm_link").id
    crate = model.body("crate").id
    node = server.scene.get_handle_by_name("/world/arm_link")
    np.testing.assert_allclose(node.wxyz, [1, 0, 0, 0], atol=1e-7)
    data.qpos[model.joint("arm_hinge").qposadr[0]] = np.pi / 2
    adr = model.jnt_qposadr[model.body_jntadr[crate]]
    data.qpos[adr:adr + 3] = (0.1, 0.2, 0.3)
    mujoco.mj_kinematics(model, data)
    scene.update(data)
    np.testing.assert_allclose(node.wxyz, [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0], atol=1e-6)
    np.testing.assert_allclose(node.position, data.xpos[arm], atol=1e-7)
    np.testing.assert_allclose(server.scene.get_handle_by_name("/world/crate").position, (0.1, 0.2, 0.3), atol=1e-7)
    # welded-to-world bodies are not resent each frame
    names = {model.body(int(b)).name for b in scene.moving_bodies}
    assert names == {"crate", "egg", "pad_left", "pad_right", "arm_link"}


def test_remove_clears_nodes(server, model):
    scene = MujocoViserScene(server, model, root="/robot")
    assert server.scene.get_handle_by_name("/robot/arm_link/arm_tip") is not None
    scene.remove()
    assert server.scene.get_handle_by_name("/robot/arm_link/arm_tip") is None
    assert scene.geom_handles == {}
