"""Schema-valid, physically plausible fake episodes (for tests and model work before the simulator).

The story of one episode (times for the default 8 s; they scale with ``duration``):
approach above the object and descend (0-3 s), close the gripper (2.5-3 s), contact onset
at ~3 s with a pinch force growing to the hold force by ~3.8 s, lift (4-5 s) with a slip
burst as the object leaves the table, transport and lower into the box (5-6 s) with a
second slip burst, release at ~6.5 s, retreat.  ``kind="failure"`` over-grasps (pinch past
the crush force: the object is damaged, an egg cracks) or under-grasps (too little force:
the object slips out during the lift).  The RGB frames show a coloured blob for the object
and a grey one for the gripper; the tactile fields are Gaussian pressure patches whose
centre drifts while slipping; the CoP is NaN whenever a finger touches nothing.

Deterministic per ``(task, seed, kind)``.
"""
from __future__ import annotations

import numpy as np

from hapticwam.data import schema
from hapticwam.data.tasks import ORIGINAL_TASKS, TaskSpec, get_task

G = 9.81
_CONTACT_EPS_N = 0.05     # below this pinch force the finger touches nothing


def _synthetic_object(spec: TaskSpec) -> dict:
    """The fake object of ``spec``: width (m), mass (kg), friction, stiffness (N/m), crush force (N),
    tactile patch sigma (x, y) in m, RGB colour -- ``spec.synthetic``, or derived from its object
    geometry and the middle of its hidden-physics ranges where the task gives none."""
    if spec.synthetic is not None:
        return dict(spec.synthetic)
    mid = {k: sum(v) / 2 for k, v in spec.hidden_ranges.items()}
    return dict(width=2 * spec.object.size[1], mass=mid["mass"], friction=mid["friction"], stiffness=3000.0,
                crush=mid["mass"] * G / (2 * mid["friction"]) * mid["crush_ratio"],
                patch=(0.008, 0.005), colour=tuple(int(255 * c) for c in spec.object.rgba[:3]))


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _keyframes(t, times, values):
    """Smoothstep interpolation through keyframes; ``values`` (K, D) -> (len(t), D)."""
    times = np.asarray(times, float)
    values = np.asarray(values, float)
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    t0, t1 = times[seg], times[seg + 1]
    a = _smoothstep((t - t0) / np.maximum(t1 - t0, 1e-9))[:, None]
    return values[seg] * (1 - a) + values[seg + 1] * a


def _bump(t, centre, width):
    return np.exp(-0.5 * ((t - centre) / width) ** 2)


def _ticks(duration: float, stream: str) -> np.ndarray:
    rate = schema.RATES[stream]
    return np.arange(int(np.floor(duration * rate + 1e-9)) + 1) / rate


def synthetic_episode(task: str = "waffles", seed: int = 0, kind: str = "nominal",
                      duration: float = 8.0, tactile_grid: tuple[int, int] = (48, 36),
                      rgb_size: tuple[int, int] = (64, 64), failure_mode: str | None = None,
                      ) -> tuple[dict[str, np.ndarray], dict]:
    """One fake episode as ``(arrays, meta)`` in the format :func:`save_episode` writes.

    ``failure_mode`` defaults to ``"over_grasp"`` for even seeds and ``"under_grasp"`` for odd
    seeds when ``kind == "failure"``.
    """
    if task not in schema.TASKS:
        raise ValueError(f"synthetic_episode: task must be one of {schema.TASKS}, got {task!r}")
    if kind not in schema.KINDS:
        raise ValueError(f"synthetic_episode: kind must be one of {schema.KINDS}, got {kind!r}")
    if duration < 2.0:
        raise ValueError(f"synthetic_episode: duration must be >= 2 s, got {duration}")
    if kind == "failure":
        failure_mode = failure_mode or schema.FAILURE_MODES[seed % 2]
        if failure_mode not in schema.FAILURE_MODES:
            raise ValueError(f"synthetic_episode: failure_mode must be one of {schema.FAILURE_MODES}")
    else:
        failure_mode = None
    spec = get_task(task)
    obj = _synthetic_object(spec)
    rng = np.random.default_rng([seed, spec.seed_key, schema.KINDS.index(kind)])
    f = duration / 8.0
    jit = lambda s=0.08: float(rng.uniform(-s, s)) * f                      # noqa: E731
    T = dict(close=2.5 * f + jit(), contact=3.0 * f + jit(0.05), full=3.8 * f + jit(),
             lift0=4.0 * f, lift1=5.0 * f + jit(), place=6.0 * f + jit(), release=6.5 * f + jit(0.05))
    T["release_end"] = T["release"] + 0.3 * f

    # --- geometry: object on the table, a box to place it in ----------------------------
    width = obj["width"]
    z_grasp = 0.02 + 0.5 * width * 0.8
    p_obj = np.array([0.40 + rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05), z_grasp])
    p_box = np.array([0.42 + rng.uniform(-0.02, 0.02), 0.20 + rng.uniform(-0.02, 0.02)])
    p0 = np.array([0.33, -0.12, 0.30])
    key_t = [0.0, 0.45 * T["contact"], T["contact"], T["lift0"], T["lift1"], T["place"],
             T["release_end"], duration]
    key_p = [p0, [p_obj[0], p_obj[1], z_grasp + 0.10], p_obj, p_obj,
             [p_box[0], p_box[1], z_grasp + 0.12], [p_box[0], p_box[1], z_grasp + 0.01],
             [p_box[0], p_box[1], z_grasp + 0.01], [p_box[0], p_box[1], z_grasp + 0.12]]
    key_yaw = [[0.0], [0.0], [0.0], [0.0], [0.3], [0.3], [0.3], [0.3]]
    pos = lambda t: _keyframes(np.atleast_1d(t), key_t, key_p)             # noqa: E731
    yaw = lambda t: _keyframes(np.atleast_1d(t), key_t, key_yaw)[:, 0]     # noqa: E731

    # --- pinch force and slip (continuous functions of time) -------------------------------
    needed = obj["mass"] * G / (2 * obj["friction"])         # per-finger normal force to hold
    if failure_mode == "over_grasp":
        f_hold = 1.6 * obj["crush"]
    elif failure_mode == "under_grasp":
        f_hold = max(0.6 * needed, 0.65)   # below what holding needs, above the contact threshold
    else:
        f_hold = max(3.0, 2.5 * needed) * (1 + rng.uniform(-0.1, 0.1))
    t_drop = T["lift0"] + 0.45 * f if failure_mode == "under_grasp" else None
    t_off = t_drop if t_drop is not None else T["release"]

    def pinch(t):
        t = np.atleast_1d(t)
        F = f_hold * _smoothstep((t - T["contact"]) / (T["full"] - T["contact"]))
        if failure_mode == "over_grasp":     # the object gives way at the crush force
            F = np.where(F >= obj["crush"], obj["crush"] + 0.4 * (F - obj["crush"]), F)
        off = 0.25 * f if t_drop is None else 0.1 * f
        F = F * (1 - _smoothstep((t - t_off) / off))
        return np.where(F < _CONTACT_EPS_N, 0.0, F)

    def slip(t):
        t = np.atleast_1d(t)
        s = 0.45 * _bump(t, T["lift0"] + 0.2 * f, 0.12) + 0.35 * _bump(t, T["place"] - 0.1 * f, 0.12)
        if t_drop is not None:
            s = 0.95 * _bump(t, t_drop - 0.15 * f, 0.2)
        return np.clip(s, 0.0, 1.0) * (pinch(t) > 0)

    def held(t):    # the object moves with the gripper
        t = np.atleast_1d(t)
        return (t >= T["contact"]) & (t < t_off)

    def object_pos(t):
        t = np.atleast_1d(t)
        p = np.where(held(t)[:, None], pos(t), p_obj)
        after = t >= t_off
        if t_drop is not None:      # falls back onto the table where it slipped out
            p_fall = pos(np.array([t_drop]))[0]
            fall = _smoothstep((t - t_drop) / (0.3 * f))[:, None]
            landed = np.array([p_fall[0], p_fall[1], z_grasp])
            p = np.where(after[:, None], p_fall * (1 - fall) + landed * fall, p)
        else:
            p_place = pos(np.array([T["release"]]))[0]
            p = np.where(after[:, None], p_place, p)
        return p

    arrays: dict[str, np.ndarray] = {}
    # --- robot (125 Hz) -------------------------------------------------------------------
    tr = _ticks(duration, "robot")
    ee = pos(tr)
    yw = yaw(tr)
    c, s = np.cos(yw), np.sin(yw)
    quat = np.stack([np.zeros_like(c), np.cos(yw / 2), np.sin(yw / 2), np.zeros_like(c)], 1)  # Rz(yaw) Rx(pi)
    col0 = np.stack([c, s, np.zeros_like(c)], 1)
    col1 = np.stack([s, -c, np.zeros_like(c)], 1)
    cmd = _gripper_command(tr, T, width, failure_mode)
    grip = np.maximum(cmd, np.where(pinch(tr) > 0, width - pinch(tr) / obj["stiffness"], 0.0))
    grip = np.clip(grip, 0.0, schema.GRIPPER_MAX)
    r = np.hypot(ee[:, 0], ee[:, 1])
    q1 = -1.2 + 2.0 * (ee[:, 2] - 0.2)
    q2 = 1.5 - 3.0 * (r - 0.4)
    q = np.stack([np.arctan2(ee[:, 1], ee[:, 0]), q1, q2, -q1 - q2 - np.pi / 2,
                  np.full_like(r, -np.pi / 2), np.arctan2(ee[:, 1], ee[:, 0]) + yw], 1)
    arrays["robot/t"] = tr
    arrays["robot/q"] = q.astype(np.float32)
    arrays["robot/qd"] = np.gradient(q, tr, axis=0).astype(np.float32)
    arrays["robot/ee_pos"] = ee.astype(np.float32)
    arrays["robot/ee_quat"] = quat.astype(np.float32)
    arrays["robot/gripper"] = grip[:, None].astype(np.float32)
    arrays["robot/state"] = np.concatenate([ee, col0, col1, grip[:, None], q], 1).astype(np.float32)
    arrays["robot/target_pos"] = pos(np.minimum(tr + 0.05, duration)).astype(np.float32)

    # --- wrench (125 Hz): weight of the held object once it leaves the table, noisy ---------
    tw = tr.copy()
    lifted = held(tw) & (tw > T["lift0"])
    fz = -obj["mass"] * G * _smoothstep((tw - T["lift0"]) / (0.3 * f)) * lifted
    fz = fz - 0.15 * pinch(tw) / max(f_hold, 1e-6) * (tw < T["lift0"])   # pressing down while grasping
    force = np.stack([np.zeros_like(fz), np.zeros_like(fz), fz], 1)
    force += rng.normal(0, 0.02, force.shape)
    torque = np.cross(np.array([0.0, 0.0, -0.12]), force) + rng.normal(0, 0.002, force.shape)
    arrays["wrench/t"] = tw
    arrays["wrench/est"] = np.concatenate([force, torque], 1).astype(np.float32)

    # --- object (125 Hz) ------------------------------------------------------------------
    to = tr.copy()
    op = object_pos(to)
    oyaw = np.where(held(to), yaw(to), 0.0) + 0.1 * np.cumsum(slip(to)) / schema.RATES["object"]
    arrays["object/t"] = to
    arrays["object/pos"] = op.astype(np.float32)
    arrays["object/quat"] = np.stack([np.cos(oyaw / 2), 0 * oyaw, 0 * oyaw, np.sin(oyaw / 2)], 1).astype(np.float32)

    # --- action (10 Hz): deltas of the pose target + absolute gripper command --------------
    ta = _ticks(duration, "action")
    dt = 1.0 / schema.RATES["action"]
    nxt = np.minimum(ta + dt, duration)
    dpos = pos(nxt) - pos(ta)
    drot = np.stack([0 * ta, 0 * ta, yaw(nxt) - yaw(ta)], 1)
    arrays["action/t"] = ta
    arrays["action/value"] = np.concatenate(
        [dpos, drot, _gripper_command(nxt, T, width, failure_mode)[:, None]], 1).astype(np.float32)

    # --- rgb (15 Hz) ----------------------------------------------------------------------
    tv = _ticks(duration, "rgb")
    arrays["rgb/t"] = tv
    arrays["rgb/frames"] = _render_rgb(pos(tv), object_pos(tv), p_box, obj["colour"], rgb_size, rng)

    # --- tactile (8 Hz) -------------------------------------------------------------------
    tt = _ticks(duration, "tactile")
    arrays["tactile/t"] = tt
    gel, fields, state = _tactile(tt, pinch, slip, held, obj, T, tactile_grid, rng)
    arrays["tactile/gel"], arrays["tactile/fields"], arrays["tactile/state"] = gel, fields, state

    peak = float(pinch(np.linspace(0, duration, 4001)).max())
    if failure_mode == "over_grasp":
        outcome = dict(level=2, success=False, grasp_label="over_grasp", damaged=True, cracked=spec.damage == "crack")
    elif failure_mode == "under_grasp":
        outcome = dict(level=1, success=False, grasp_label="under_grasp", damaged=False, cracked=False)
    else:
        outcome = dict(level=3, success=True, grasp_label="clean", damaged=False, cracked=False)
    outcome["pinch_peak_n"] = round(peak, 4)
    meta = dict(
        schema_version=schema.SCHEMA_VERSION, task=task, seed=int(seed), kind=kind,
        failure_mode=failure_mode, text=spec.text, rates=dict(schema.RATES),
        tactile_grid=[int(x) for x in tactile_grid], rgb_size=[int(x) for x in rgb_size],
        duration=float(duration), outcome=outcome, source="synthetic",
        hidden=dict(mass_kg=obj["mass"], friction=obj["friction"], stiffness_n_per_m=obj["stiffness"],
                    crush_force_n=obj["crush"], object_width_m=width,
                    phase_times={k: round(v, 4) for k, v in T.items()}),
        streams_present=list(schema.RATES),
    )
    return arrays, meta


def _gripper_command(t, T, width, failure_mode):
    closed = width - (0.012 if failure_mode == "over_grasp" else 0.002)
    a = _smoothstep((t - T["close"]) / (T["contact"] - T["close"]))
    b = _smoothstep((t - T["release"]) / (T["release_end"] - T["release"]))
    return schema.GRIPPER_MAX * (1 - a) + closed * a * (1 - b) + schema.GRIPPER_MAX * a * b


def _render_rgb(ee, op, p_box, colour, rgb_size, rng):
    """(T, H, W, 3) uint8 top-down view: table, box, object blob, gripper blob."""
    h, w = rgb_size
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)

    def px(p):   # world x in [0.2, 0.6] -> rows, y in [-0.25, 0.35] -> columns
        return ((p[..., 0] - 0.2) / 0.4 * h).astype(np.float32), ((p[..., 1] + 0.25) / 0.6 * w).astype(np.float32)

    img = np.empty((len(ee), h, w, 3), np.float32)
    img[...] = np.array([120, 95, 70], np.float32) + (v / h * 20)[..., None]     # wooden table
    br, bc = px(np.asarray(p_box))
    box = (np.abs(v - br) < 0.12 * h) & (np.abs(u - bc) < 0.12 * w)
    img[:, box] = (60, 60, 75)
    scale = h / 64.0
    for p, col, base in ((op, colour, 5.0), (ee, (150, 150, 150), 3.5)):
        r, c = px(p)
        rad = scale * base * (1 + 4.0 * np.clip(p[:, 2] - 0.02, 0, None))[:, None, None]
        d2 = (v[None] - r[:, None, None]) ** 2 + (u[None] - c[:, None, None]) ** 2
        a = np.clip(rad - np.sqrt(d2) + 0.5, 0, 1)[..., None]
        img = img * (1 - a) + np.asarray(col, np.float32) * a
    img += rng.normal(0, 2.0, img.shape[1:]).astype(np.float32)                 # fixed sensor pattern
    return np.clip(img, 0, 255).astype(np.uint8)


def _tactile(tt, pinch, slip, held, obj, T, grid, rng):
    """Gel images (T, 2, H, W, 3) uint8, fields (T, 2, 8, H, W) float16, state (T, 2, 11) float32."""
    gw, gh = grid
    lx, ly = schema.PAD_SIZE
    xs = (np.arange(gw) + 0.5) / gw * lx - lx / 2            # pad x along W (m)
    ys = (np.arange(gh) + 0.5) / gh * ly - ly / 2            # pad y along H (m)
    Y, X = np.meshgrid(ys, xs, indexing="ij")                # (H, W)
    n = len(tt)
    dt = 1.0 / schema.RATES["tactile"]
    sx, sy = obj["patch"]
    F_all = pinch(tt)
    S_all = slip(tt)
    # slip displaces the contact patch along the pad's x axis (the object slides down)
    drift = -0.004 * np.cumsum(S_all) * dt / 0.125
    fields = np.zeros((n, 2, schema.N_MECH, gh, gw), np.float32)
    state = np.zeros((n, 2, schema.N_CONTACT_STATE), np.float32)
    gel = np.empty((n, 2, gh, gw, 3), np.float32)
    gel[...] = (70, 95, 135)
    markers = ((np.arange(gh)[:, None] % 6 == 3) & (np.arange(gw)[None] % 6 == 3))
    gel[:, :, markers] = (25, 30, 40)
    weight = obj["mass"] * G
    for fi in range(2):
        c0 = np.array([rng.uniform(-0.004, 0.004), rng.uniform(-0.003, 0.003)])
        gain = 1.0 + rng.uniform(-0.05, 0.05)
        prev_cx = None
        for k in range(n):
            F = F_all[k] * (1.0 + (0.04 if fi else -0.04))
            cx, cy = c0[0] + drift[k], c0[1]
            if prev_cx is None:
                prev_cx = cx
            g = np.exp(-0.5 * (((X - cx) / sx) ** 2 + ((Y - cy) / sy) ** 2))
            d_max = min(2.0, 0.12 * F)                                    # mm
            depth = np.maximum(0.0, d_max * (g - 0.1) / 0.9)
            mask = depth > 0
            wsum = depth.sum()
            if F <= 0 or wsum <= 0:                                       # touching nothing
                state[k, fi, 7:9] = np.nan
                prev_cx = cx
                continue
            fz_taxel = gain * F * depth / wsum
            ft = 0.5 * weight * float(held(np.array([tt[k]]))[0] and tt[k] > T["lift0"])
            fields[k, fi, 0] = 0.3 * d_max * (X - cx) / sx * g + 250 * (cx - c0[0]) * g      # deform_x (mm)
            fields[k, fi, 1] = 0.3 * d_max * (Y - cy) / sy * g                             # deform_y (mm)
            fields[k, fi, 2] = depth
            fields[k, fi, 3] = 1e3 * (cx - prev_cx) * mask                                 # shear_x (mm)
            fields[k, fi, 4] = 0.0
            fields[k, fi, 5] = gain * ft * depth / wsum                                    # force_x (N)
            fields[k, fi, 6] = 0.0
            fields[k, fi, 7] = fz_taxel
            w = depth / wsum
            cop_x, cop_y = float((w * X).sum()), float((w * Y).sum())
            state[k, fi] = (ft, 0.0, F, cop_y * F, -cop_x * F, 0.0,
                            mask.mean() * lx * ly, cop_x, cop_y, S_all[k], mask.mean())
            shade = np.clip(depth / 0.6, 0, 1)[..., None]                  # lit where pressed
            gel[k, fi] = gel[k, fi] * (1 - 0.6 * shade) + np.array([235, 215, 190]) * 0.6 * shade
            prev_cx = cx
    gel += rng.normal(0, 1.5, gel.shape[2:]).astype(np.float32)
    return np.clip(gel, 0, 255).astype(np.uint8), fields.astype(np.float16), state


def write_synthetic_dataset(root, tasks=ORIGINAL_TASKS, kinds=("nominal", "nominal", "failure"),
                            tactile_grid=(48, 36), rgb_size=(64, 64), val_fraction: float = 0.11):
    """A small finalized dataset of synthetic episodes in ``root`` (tests, model development);
    episode ``i`` of each task has kind ``kinds[i]`` and seed ``i``.  Returns ``root``."""
    from hapticwam.data.manifest import DatasetWriter
    w = DatasetWriter(root, {"name": "synthetic", "collect": {"val_fraction": val_fraction}}, ["synthetic"])
    for task in tasks:
        for i, kind in enumerate(kinds):
            a, m = synthetic_episode(task, i, kind, tactile_grid=tactile_grid, rgb_size=rgb_size)
            w.add(f"{task}-{kind}-{i:03d}", a, m)
    w.finalize()
    return root
