"""A tour of the rig in pictures (used by ``notebooks/00_rig_tour.ipynb`` and quickstart).

:func:`grasp_recording` runs one expert episode and keeps its streams;
the ``plot_*`` functions turn it into matplotlib figures: the scene camera, each tactile
modality at the moment of peak pinch (gel image, depth, shear as arrows, normal force),
and the contact state over the grasp.  :func:`write_tour` saves them as PNG files.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
    try:
        import IPython  # noqa: F401  (inside Jupyter keep the inline backend)
        if IPython.get_ipython() is None:
            matplotlib.use("Agg")
    except ImportError:
        matplotlib.use("Agg")
import matplotlib.pyplot as plt
import mujoco
import numpy as np

from hapticwam.configs import ExperimentConfig, SimConfig
from hapticwam.data import schema
from hapticwam.fileio import atomic_write

CH = {n: i for i, n in enumerate(schema.MECH_CHANNELS)}
ST = {n: i for i, n in enumerate(schema.CONTACT_STATE)}


def grasp_recording(task: str = "waffles", seed: int = 101, cfg: SimConfig | None = None):
    """(env, arrays, meta) of one recorded expert episode."""
    from hapticwam.sim.collect import record_episode
    from hapticwam.sim.env import make_env
    env = make_env(task, cfg or SimConfig(), record=True)
    arrays, meta = record_episode(env, seed)
    return env, arrays, meta


def scene_image(env, size: int = 320) -> np.ndarray:
    """A larger render of the scene camera at the env's current state, (size, size, 3) uint8."""
    r = mujoco.Renderer(env.model, size, size)
    r.update_scene(env.data, camera="scene")
    img = r.render().copy()
    r.close()
    return img


def peak_tick(arrays: dict) -> int:
    fz = arrays["tactile/state"][:, :, ST["fz"]].mean(axis=1)
    return int(np.argmax(fz))


def plot_scene(env, arrays) -> plt.Figure:
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.6))
    axes[0].imshow(scene_image(env))
    axes[0].set_title("scene camera (320 px render)")
    frames = arrays["rgb/frames"]
    i = peak_tick(arrays)
    t_peak = arrays["tactile/t"][i]
    j = int(np.searchsorted(arrays["rgb/t"], t_peak))
    axes[1].imshow(frames[0])
    axes[1].set_title(f"recorded RGB t=0 s ({frames.shape[1]}x{frames.shape[2]})")
    axes[2].imshow(frames[min(j, len(frames) - 1)])
    axes[2].set_title(f"recorded RGB at peak pinch t={t_peak:.1f} s")
    for a in axes:
        a.axis("off")
    fig.tight_layout()
    return fig


def plot_tactile_modalities(arrays, finger: int = 0) -> plt.Figure:
    """Gel image, indentation depth, shear arrows and normal-force field at peak pinch."""
    i = peak_tick(arrays)
    f = arrays["tactile/fields"][i, finger].astype(np.float32)        # (8, H, W)
    gel = arrays["tactile/gel"][i, finger]
    H, W = f.shape[1:]
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.2))
    axes[0].imshow(gel)
    axes[0].set_title("gel image")
    im = axes[1].imshow(f[CH["depth"]], cmap="magma")
    axes[1].set_title("indentation depth (mm)")
    fig.colorbar(im, ax=axes[1], fraction=0.035)
    dx, dy = f[CH["deform_x"]], f[CH["deform_y"]]
    step = max(1, W // 16)
    yy, xx = np.mgrid[0:H:step, 0:W:step]
    axes[2].imshow(np.hypot(dx, dy), cmap="Greys")
    axes[2].quiver(xx, yy, dx[::step, ::step], -dy[::step, ::step], color="tab:red", scale=None)
    axes[2].set_title("gel deformation (arrows, mm)")
    im = axes[3].imshow(f[CH["force_z"]], cmap="viridis")
    axes[3].set_title("distributed normal force (N/taxel)")
    fig.colorbar(im, ax=axes[3], fraction=0.035)
    for a in axes:
        a.set_xticks([]); a.set_yticks([])
    st = arrays["tactile/state"][i, finger]
    fig.suptitle(f"finger {finger} at t={arrays['tactile/t'][i]:.2f} s: fz={st[ST['fz']]:.1f} N, "
                 f"area={st[ST['area']] * 1e6:.0f} mm², slip={st[ST['slip']]:.2f}")
    fig.tight_layout()
    return fig


def plot_contact_state(arrays, meta=None) -> plt.Figure:
    """The 11-dim contact state of both fingers and the arm-side wrench over the episode."""
    t = arrays["tactile/t"]
    s = arrays["tactile/state"]
    fig, axes = plt.subplots(4, 1, figsize=(9, 7.5), sharex=True)
    for f, ls in ((0, "-"), (1, "--")):
        axes[0].plot(t, s[:, f, ST["fz"]], ls, label=f"fz finger {f}")
        axes[0].plot(t, np.hypot(s[:, f, ST["fx"]], s[:, f, ST["fy"]]), ls, label=f"|f_t| finger {f}")
        axes[1].plot(t, s[:, f, ST["cop_x"]] * 1000, ls, label=f"CoP x finger {f}")
        axes[1].plot(t, s[:, f, ST["cop_y"]] * 1000, ls, label=f"CoP y finger {f}")
        axes[2].plot(t, s[:, f, ST["slip"]], ls, label=f"slip finger {f}")
        axes[2].plot(t, s[:, f, ST["mask_frac"]], ls, label=f"mask fraction finger {f}")
    tw, w = arrays["wrench/t"], arrays["wrench/est"]
    for k, n in enumerate("xyz"):
        axes[3].plot(tw, w[:, k], label=f"arm-side F{n}")
    axes[0].set_ylabel("N"); axes[1].set_ylabel("mm (NaN: no contact)"); axes[3].set_ylabel("N")
    axes[3].set_xlabel("time (s)")
    for a in axes:
        a.legend(fontsize=7, ncol=3, loc="upper left")
        a.grid(alpha=0.3)
    title = "contact state over a grasp"
    if meta:
        title += f" ({meta['task']}, seed {meta['seed']}, outcome level {meta['outcome']['level']})"
    axes[0].set_title(title)
    fig.tight_layout()
    return fig


def write_tour(out_dir, cfg: ExperimentConfig | None = None, task: str = "waffles", seed: int = 101) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env, arrays, meta = grasp_recording(task, seed, cfg.sim if cfg else None)
    paths = []
    for name, fig in (("scene.png", plot_scene(env, arrays)),
                      ("tactile_modalities.png", plot_tactile_modalities(arrays)),
                      ("contact_state.png", plot_contact_state(arrays, meta))):
        p = atomic_write(out / name, lambda f: fig.savefig(f, format="png", dpi=90))
        plt.close(fig)
        paths.append(p)
    env.close()
    return paths
