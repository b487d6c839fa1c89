"""``bench sim``: simulator throughput -- physics, tactile evaluation, rendering, whole episodes.

Every number comes from one process on one core (MuJoCo steps single-threaded; OpenCV is set
to one thread for the run).  The step-rate loops start from a *grasp-like state* (the scripted
expert on ``--task`` has closed on the object and lifted it, so both pads are in contact) and
report the best of ``repeats`` runs; the episode rates time whole expert episodes, recorded and
replayed as in evaluation.  Wall-clock numbers depend on what else runs on a shared machine, so
``cpu_share`` says how much of a core the bench got and ``cpu_time_based`` repeats every rate and
ratio from this process's CPU time.  ``targets`` are the issue's goals, reported, never asserted.
``--quick`` shortens every loop and truncates the episodes (a smoke run for CI).
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

TARGETS = {"realtime_factor": 15.0, "realtime_factor_full": 1.0, "tactile_8hz_cost_ratio": 1.5,
           "eval_realtime_factor": 30.0}
REPLAN_EVERY = 8          # rows between two replans of the deployed HapticWAM policies (PolicyConfig.n_execute)
# loop lengths (physics steps / renders / action steps), full run and --quick
LOOPS = {
    False: dict(physics=20000, tactile=3000, tactile_8hz=20000, tactile_full=100, render=200,
                episode_actions=None, full_episode_actions=None, repeats=3),
    True: dict(physics=2000, tactile=200, tactile_8hz=2000, tactile_full=10, render=10,
               episode_actions=20, full_episode_actions=5, repeats=1),
}
FULL_GRID = (384, 288)


def add_parser(sub, parents) -> argparse.ArgumentParser:
    p = sub.add_parser("sim", parents=parents, help="simulator steps/s, tactile cost, render time, real-time factor",
                       description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short loops and truncated episodes (smoke run)")
    p.add_argument("--task", default="waffles", help="task of the grasp-like state and the episodes")
    p.add_argument("--seed", type=int, default=101, help="episode seed (default 101)")
    return p


# --- the grasp-like state ------------------------------------------------------------------------
def grasp_state(env, seed: int):
    """Run the expert until the object is lifted and held; return :func:`get_state` of that moment."""
    from hapticwam.sim.expert import ScriptedExpert

    env.reset(seed=seed)
    ex = ScriptedExpert(env, "nominal", seed=seed)
    while not (ex.phase == "post" and ex.seg_i >= 2) and not ex.done:
        env.step(ex.act())
    return get_state(env.model, env.data)


def get_state(model, data):
    """(state vector, signature): everything ``mj_step`` integrates, controls included."""
    import mujoco
    import numpy as np

    spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state, spec


def set_state(model, data, state, spec) -> None:
    import mujoco
    mujoco.mj_setState(model, data, state, spec)
    mujoco.mj_forward(model, data)


def best_rate(fn, n: int, repeats: int) -> tuple[float, float]:
    """Highest (wall-clock, process-CPU) rate of the loop body over ``repeats`` runs of ``fn(n)``."""
    wall, cpu = 0.0, 0.0
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn(n)
        wall = max(wall, n / (time.perf_counter() - w0))
        cpu = max(cpu, n / max(time.process_time() - c0, 1e-9))
    return wall, cpu


# --- loops -----------------------------------------------------------------------------------------
def step_rates(env, state, spec, loops: dict, grid_env=None) -> dict:
    """Steps/s from the grasp-like state, each loop restoring it first and holding the controls.

    ``physics_only``: ``mj_step`` with ``mjDSBL_SENSOR`` set (the env's default); ``tactile_native``:
    + the native tactile stage (``mj_sensorVel``) every step, 48 x 36 taxels per pad; ``tactile``:
    + the whole evaluation every step (native stage + :meth:`TactileSensor.read`: fields and contact
    state), the worst case; ``tactile_8hz``: the evaluation on 8 Hz ticks only (:class:`TactileClock`),
    as the env runs it; ``tactile_full``: every-step evaluation at 384 x 288 (``grid_env``).
    """
    import mujoco
    from hapticwam.sim.fingertip import TactileClock, evaluate_sensors

    m, d, sensor = env.model, env.data, env.tactile
    if not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_SENSOR):
        raise RuntimeError("bench sim: the env must run with mjDSBL_SENSOR set (fingertip.disable_sensors)")
    reps = loops["repeats"]

    def physics(n):
        set_state(m, d, state, spec)
        for _ in range(n):
            mujoco.mj_step(m, d)

    def native(n):
        set_state(m, d, state, spec)
        for _ in range(n):
            mujoco.mj_step(m, d)
            evaluate_sensors(m, d)

    def tactile(n, e=env):
        em, ed, es = e.model, e.data, e.tactile
        set_state(em, ed, state, spec)
        es.reset()
        for _ in range(n):
            mujoco.mj_step(em, ed)
            evaluate_sensors(em, ed)
            es.read(em, ed, render_gel=False)

    def tactile_8hz(n):
        set_state(m, d, state, spec)
        sensor.reset()
        clock = TactileClock(t0=d.time)
        for _ in range(n):
            if clock.step(m, d):
                sensor.read(m, d, render_gel=False)

    physics(200)                                                  # warm caches
    out = {
        "physics_only_steps_per_s": best_rate(physics, loops["physics"], reps),
        "tactile_native_steps_per_s": best_rate(native, loops["tactile"], reps),
        "tactile_steps_per_s": best_rate(tactile, loops["tactile"], reps),
        "tactile_8hz_steps_per_s": best_rate(tactile_8hz, loops["tactile_8hz"], reps),
    }
    if grid_env is not None:
        out["tactile_full_steps_per_s"] = best_rate(lambda n: tactile(n, grid_env), loops["tactile_full"], reps)
    return out


def render_ms(env, state, spec, n: int, repeats: int) -> tuple[float, float]:
    """Milliseconds of one scene-camera render (``update_scene`` + ``render``) at the rig's size (64 x 64)."""
    import mujoco
    from hapticwam.sim.scene import CAMERA_NAME

    h, w = env.cfg.rgb_size
    set_state(env.model, env.data, state, spec)
    renderer = mujoco.Renderer(env.model, h, w)
    try:
        renderer.update_scene(env.data, camera=CAMERA_NAME)
        renderer.render()                                          # context + upload, untimed

        def loop(k):
            for _ in range(k):
                renderer.update_scene(env.data, camera=CAMERA_NAME)
                renderer.render()
        wall, cpu = best_rate(loop, n, repeats)
        return 1000.0 / wall, 1000.0 / cpu
    finally:
        renderer.close()


def episode_rate(task: str, seed: int, grid, record: bool, max_actions: int | None) -> dict:
    """One expert episode with rendering and gel images on: sim s / wall s (and / CPU s).

    Reset, physics, controller, wrench, tactile at 8 Hz, 15 Hz rendering, gel images and (with
    ``record``) stream arrays: ``realtime_factor`` at 48 x 36.  ``realtime_factor_full`` runs at
    384 x 288 unrecorded: a full-grid episode's float32 field lists hold ~0.8 GB, and recording
    is list appends that cost no time.
    """
    from hapticwam.configs import SimConfig
    from hapticwam.sim.env import make_env
    from hapticwam.sim.expert import run_expert_episode

    env = make_env(task, SimConfig(render=True, tactile_grid=tuple(grid)), record=record)
    try:
        env.reset(seed=seed)                                       # untimed: first-render set-up
        w0, c0 = time.perf_counter(), time.process_time()
        run_expert_episode(env, seed, max_steps=max_actions)
        if record:
            env.episode_arrays()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        return {"sim_s": env.time, "wall_s": wall, "cpu_s": cpu, "steps": env.step_count,
                "rate": (env.time / wall, env.time / cpu)}
    finally:
        env.close()


def eval_episode_rate(task: str, seed: int, max_actions: int | None) -> dict:
    """The expert's rows of ``seed`` (run untimed first) replayed on a rig without recording that draws
    the scene image only at every ``REPLAN_EVERY``-th row: sim s / wall s (and / CPU s)."""
    from hapticwam.configs import SimConfig
    from hapticwam.sim.env import make_env
    from hapticwam.sim.expert import run_expert_episode

    env = make_env(task, SimConfig(render=True), record=False)
    try:
        _, _, expert = run_expert_episode(env, seed, max_steps=max_actions)
        rows = list(expert.trace["action"])
        want = {"keys": ("rgb",)}
        env.image_demand = lambda: want["keys"]
        w0, c0 = time.perf_counter(), time.process_time()
        env.reset(seed=seed)
        for i, a in enumerate(rows):
            want["keys"] = ("rgb",) if i % REPLAN_EVERY == 0 else ()
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        return {"sim_s": env.time, "wall_s": wall, "cpu_s": cpu, "rate": (env.time / wall, env.time / cpu)}
    finally:
        env.close()


def run(args) -> dict:
    import cv2
    import mujoco
    from hapticwam.configs import SimConfig
    from hapticwam.sim.env import make_env
    from hapticwam.sim.tasks import pad_object_forces

    loops = LOOPS[bool(args.quick)]
    threads0 = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        env = make_env(args.task, SimConfig(render=False))
        state, spec = grasp_state(env, args.seed)
        set_state(env.model, env.data, state, spec)
        grasp = {"task": args.task, "seed": args.seed, "t": float(env.data.time), "ncon": int(env.data.ncon),
                 "pad_forces_n": [round(float(f), 3) for f in pad_object_forces(env.scene, env.data)]}
        full_env = make_env(args.task, SimConfig(render=False, tactile_grid=FULL_GRID))
        full_env.reset(seed=args.seed)                             # same hidden physics in the model
        rates = step_rates(env, state, spec, loops, grid_env=full_env)
        r_ms = render_ms(env, state, spec, loops["render"], loops["repeats"])
        ep = episode_rate(args.task, args.seed, SimConfig().tactile_grid, True, loops["episode_actions"])
        ep_full = episode_rate(args.task, args.seed, FULL_GRID, False, loops["full_episode_actions"])
        ep_eval = eval_episode_rate(args.task, args.seed, loops["episode_actions"])
    finally:
        cv2.setNumThreads(threads0)

    result = summarize(rates, r_ms, ep, ep_full, clock=0)
    result["eval_realtime_factor"] = round(ep_eval["rate"][0], 2)
    result.update({
        "episode_sim_s": round(ep["sim_s"], 3),
        "episode_wall_s": round(ep["wall_s"], 3),
        "episode_full_sim_s": round(ep_full["sim_s"], 3),
        "episode_full_wall_s": round(ep_full["wall_s"], 3),
        # share of the wall clock this process got on its core while timed: well below 1 means
        # other jobs competed for the CPU and the wall-clock numbers above are pessimistic
        "cpu_share": round((ep["cpu_s"] + ep_full["cpu_s"]) / (ep["wall_s"] + ep_full["wall_s"]), 3),
        "cpu_time_based": {**summarize(rates, r_ms, ep, ep_full, clock=1),
                           "eval_realtime_factor": round(ep_eval["rate"][1], 2)},
        "grasp_state": grasp,
        "mujoco_version": mujoco.__version__,
        "threads": 1,
        "quick": bool(args.quick),
        "targets": dict(TARGETS),
    })
    result["meets_targets"] = {
        "realtime_factor": result["realtime_factor"] >= TARGETS["realtime_factor"],
        "realtime_factor_full": result["realtime_factor_full"] >= TARGETS["realtime_factor_full"],
        "tactile_8hz_cost_ratio": result["tactile_8hz_cost_ratio"] <= TARGETS["tactile_8hz_cost_ratio"],
        "eval_realtime_factor": result["eval_realtime_factor"] >= TARGETS["eval_realtime_factor"],
    }
    return result


def summarize(rates: dict, r_ms, ep: dict, ep_full: dict, clock: int) -> dict:
    """The benchmark keys from one clock: 0 = wall clock, 1 = process CPU time.

    ``tactile*_eval_ms``: one evaluation (both pads), from the difference of the step times;
    ``tactile*_cost_ratio``: physics-only steps/s over the tactile loop's.
    """
    r = {k: v[clock] for k, v in rates.items()}
    phys = r["physics_only_steps_per_s"]
    return {
        **{k: round(v, 1) for k, v in r.items()},
        "tactile_eval_ms": round(1e3 / r["tactile_steps_per_s"] - 1e3 / phys, 4),
        "tactile_full_eval_ms": round(1e3 / r["tactile_full_steps_per_s"] - 1e3 / phys, 3),
        "render_ms": round(r_ms[clock], 3),
        "realtime_factor": round(ep["rate"][clock], 2),
        "realtime_factor_full": round(ep_full["rate"][clock], 3),
        "tactile_cost_ratio": round(phys / r["tactile_steps_per_s"], 3),
        "tactile_8hz_cost_ratio": round(phys / r["tactile_8hz_steps_per_s"], 3),
        "tactile_full_cost_ratio": round(phys / r["tactile_full_steps_per_s"], 2),
        "steps_per_episode": int(ep["steps"]),
    }
