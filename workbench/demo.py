"""A small stand-in scene for the 3D view, usable before (and beside) the UR3 scene.

``demo_model()`` holds one geom of every type the converter handles: a table plane, a
box resting on it, two fingertip pads (boxes) on slide joints that squeeze an
ellipsoid "egg", a capsule arm link, a cylinder, a sphere, an inline mesh with a
material colour, and a tactile skin in hidden geom group 5.

Run ``python -m workbench.demo [--port N] [--host H] [--seconds S]`` to watch it in a browser:
the pads close on the egg and the contact forces (``mj_contactForce``) are drawn as arrows,
the pad CoP as markers and a synthetic pressure field on each pad.  Like every Viser server
of the workbench it listens on 127.0.0.1 only unless ``--host`` says otherwise.
"""
from __future__ import annotations

import mujoco
import numpy as np

from hapticwam.data.schema import PAD_SIZE

PAD_HALF = (PAD_SIZE[0] / 2, PAD_SIZE[1] / 2)  # pad face half sizes (x length, y width)
PAD_THICK = 0.004                              # pad box half thickness (m)

DEMO_XML = f"""
<mujoco model="hapticwam_demo">
  <option timestep="0.002" cone="elliptic" impratio="10"/>
  <asset>
    <material name="tetra_mat" rgba="0.9 0.6 0.1 1"/>
    <mesh name="tetra" vertex="0 0 0  0.05 0 0  0 0.05 0  0 0 0.05"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="plane" size="0.6 0.4 0.01" rgba="0.8 0.8 0.75 1"/>
    <body name="crate" pos="0.25 -0.15 0.03">
      <freejoint/>
      <geom name="crate_box" type="box" size="0.05 0.04 0.03" rgba="0.2 0.4 0.8 1"/>
    </body>
    <body name="egg" pos="0 0 0.03">
      <freejoint/>
      <geom name="egg_shell" type="ellipsoid" size="0.02 0.02 0.028" rgba="0.95 0.9 0.75 1"
            condim="4" solref="0.004 1"/>
    </body>
    <body name="pad_left" pos="0 0.06 0.03" quat="0.7071068 0.7071068 0 0">
      <joint name="slide_left" type="slide" axis="0 0 1" range="-0.05 0.05"/>
      <geom name="pad_left_box" type="box" size="{PAD_HALF[0]} {PAD_HALF[1]} {PAD_THICK}"
            pos="0 0 -{PAD_THICK}" rgba="0.3 0.3 0.3 1" condim="4" solref="0.004 1"/>
      <geom name="pad_left_skin" type="box" size="{PAD_HALF[0]} {PAD_HALF[1]} 0.0005"
            group="5" contype="0" conaffinity="0" rgba="0 1 0 0.5"/>
    </body>
    <body name="pad_right" pos="0 -0.06 0.03" quat="0.7071068 -0.7071068 0 0">
      <joint name="slide_right" type="slide" axis="0 0 1" range="-0.05 0.05"/>
      <geom name="pad_right_box" type="box" size="{PAD_HALF[0]} {PAD_HALF[1]} {PAD_THICK}"
            pos="0 0 -{PAD_THICK}" rgba="0.3 0.3 0.3 1" condim="4" solref="0.004 1"/>
      <geom name="pad_right_skin" type="box" size="{PAD_HALF[0]} {PAD_HALF[1]} 0.0005"
            group="5" contype="0" conaffinity="0" rgba="0 1 0 0.5"/>
    </body>
    <body name="arm_link" pos="-0.2 0 0.25">
      <joint name="arm_hinge" type="hinge" axis="0 1 0"/>
      <geom name="arm_capsule" type="capsule" fromto="0 0 0  0.15 0 0" size="0.025"
            rgba="0.6 0.6 0.65 1" contype="0" conaffinity="0"/>
      <geom name="arm_cylinder" type="cylinder" pos="0 0 0" size="0.035 0.03" euler="90 0 0"
            rgba="0.15 0.5 0.55 1" contype="0" conaffinity="0"/>
      <geom name="arm_tip" type="sphere" pos="0.15 0 0" size="0.03" rgba="0.7 0.2 0.2 1"
            contype="0" conaffinity="0"/>
    </body>
    <body name="tetra_body" pos="-0.25 0.2 0.0">
      <geom type="mesh" mesh="tetra" material="tetra_mat"/>
    </body>
  </worldbody>
  <actuator>
    <position name="close_left" joint="slide_left" kp="2000" forcerange="-20 20"/>
    <position name="close_right" joint="slide_right" kp="2000" forcerange="-20 20"/>
  </actuator>
</mujoco>
"""


def demo_model() -> mujoco.MjModel:
    """Compile the demo scene (see the module docstring)."""
    return mujoco.MjModel.from_xml_string(DEMO_XML)


def pad_poses(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[np.ndarray, np.ndarray]]:
    """World ``(pos (3,), rot (3, 3))`` of the two pad faces (pad frame: z into the object)."""
    out = []
    for name in ("pad_left", "pad_right"):
        b = model.body(name).id
        out.append((data.xpos[b].copy(), data.xmat[b].reshape(3, 3).copy()))
    return out


def squeeze(model: mujoco.MjModel, data: mujoco.MjData, closing: float = 0.05,
            seconds: float = 0.4) -> None:
    """Drive both pads towards the egg (slide targets ``closing`` m) for ``seconds``."""
    data.ctrl[:] = closing
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)


def demo_field(grid_hw: tuple[int, int] = (36, 48), pressed: bool = True,
               sigma: float = 0.006) -> np.ndarray:
    """A synthetic ``(H, W)`` pressure bump at the pad centre (zeros when not pressed)."""
    from workbench.overlay_geometry import pad_cell_centers

    if not pressed:
        return np.zeros(grid_hw)
    return np.exp(-(pad_cell_centers(grid_hw) ** 2).sum(-1) / (2 * sigma ** 2))


def main(port: int = 8080, seconds: float = 0.0, host: str | None = None) -> None:
    """Serve the demo at ``http://<host>:<port>`` (default 127.0.0.1): the pads close and open in a
    loop, for ``seconds`` (0: until Ctrl-C)."""
    import time

    from workbench.overlay_geometry import contact_forces
    from workbench.overlays import CopMarker, ForceArrows, PadHeatmap
    from workbench.view import DEFAULT_HOST, server_url, start_server, stop_server
    from workbench.viser_scene import MujocoViserScene

    model = demo_model()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    server = start_server(port, host or DEFAULT_HOST)
    print(f"workbench.demo: open {server_url(server)}", flush=True)
    server.initial_camera.position = (0.45, -0.55, 0.4)
    server.initial_camera.look_at = (0.0, 0.0, 0.05)
    scene = MujocoViserScene(server, model)
    arrows = ForceArrows(server, "/overlays/contacts/forces")
    heat = [PadHeatmap(server, f"/overlays/pads/{i}") for i in range(2)]
    cops = [CopMarker(server, f"/overlays/pads/{i}/cop") for i in range(2)]
    pads = {model.geom(n).id for n in ("pad_left_box", "pad_right_box")}
    t0 = time.time()
    try:
        while seconds <= 0 or time.time() - t0 < seconds:
            data.ctrl[:] = 0.05 if (data.time % 3.0) < 1.5 else 0.0
            for _ in range(17):  # a ~30 Hz view of 500 Hz physics
                mujoco.mj_step(model, data)
            points, forces = contact_forces(model, data, pads)
            pressed = len(points) > 0
            with server.atomic():
                scene.update(data)
                arrows.set(points, forces)
                for i, (pos, rot) in enumerate(pad_poses(model, data)):
                    heat[i].set_pose(pos, rot)
                    heat[i].set(demo_field(pressed=pressed), vmin=0.0, vmax=1.0)
                    cops[i].set_from_pad(pos, rot, (0.0, 0.0) if pressed else (np.nan, np.nan))
            time.sleep(1 / 30)
    finally:
        stop_server(server)


def _parse_args(argv=None):
    import argparse
    p = argparse.ArgumentParser(prog="python -m workbench.demo", description="the 3D view's stand-in scene")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--host", default=None, help="interface to listen on (default 127.0.0.1)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    return p.parse_args(argv)


if __name__ == "__main__":
    _args = _parse_args()
    main(_args.port, _args.seconds, _args.host)
