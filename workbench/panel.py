"""A notebook control panel for live trials: ipywidgets around a :class:`~workbench.live.LiveSession`.

    p = panel(task="waffles", seed=101, model="expert")     # an ipywidgets.VBox; display(p)
    p.step_button.click()                                  # presses "step" (ipywidgets' public API)
    p.zero_contact.value = True                            # the "zero contact package" toggle
    p.session.series.arrays()                              # the plotted data

Code presses the widgets as a user does: ``button.click()`` runs a button's click handlers and
assigning ``.value`` fires a widget's observers (the ``_on_*`` methods).
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import ipywidgets as widgets
import numpy as np
from matplotlib.figure import Figure

from hapticwam.data import schema
from workbench.live import LiveSession
from workbench.predicted import EVENT_COLORS

MODEL_NAMES = ("teacher", "student", "dp")
PLOT_SIZE = (7.0, 4.2)     # inches
PLOT_DPI = 80


def available_models(checkpoints: str | Path) -> dict[str, str]:
    """``{"expert": "expert", name: checkpoint dir}`` for each of teacher / student / dp present."""
    out = {"expert": "expert"}
    for name in MODEL_NAMES:
        d = Path(checkpoints) / name
        if (d / "config.json").is_file():
            out[name] = str(d)
    return out


class WorkbenchPanel(widgets.VBox):
    """The panel (module docstring); ``session`` is the LiveSession it drives on ``server`` (one is
    started when None), ``plot`` the matplotlib plot of the last replan's event probabilities (+1 s,
    chosen candidate) and each finger's measured pinch force over time, re-rendered in place (an
    ``ipywidgets.Image`` holding the figure's PNG) as the trial runs."""

    def __init__(self, task: str = "waffles", seed: int = 101, model: Any = "expert",
                 checkpoints: str | Path = "data_samples/checkpoints", server=None, profile: str = "ci",
                 seeds=tuple(range(101, 111)), run_steps: int = 20, plot_every: int = 5):
        from workbench.view import server_url, start_server
        self.models = available_models(checkpoints)
        if not isinstance(model, str):                      # a policy object
            self.models["custom"] = model
            model = "custom"
        elif model not in self.models:
            raise ValueError(f"panel: model {model!r} is not available; choose from {sorted(self.models)} "
                             f"(teacher / student / dp need {Path(checkpoints)}/<name>/config.json)")
        self.owns_server = server is None
        self.server = start_server() if server is None else server
        self.url = server_url(self.server)
        self.plot_every = max(1, int(plot_every))
        seeds = sorted({int(s) for s in seeds} | {int(seed)})

        # task / seed / model dropdowns (models: "expert" plus teacher / student / dp where
        # checkpoints/<name>/config.json exists, or "custom" for a policy object passed as model)
        self.task = widgets.Dropdown(options=list(schema.TASKS), value=task, description="task")
        self.seed = widgets.Dropdown(options=seeds, value=int(seed), description="seed")
        self.model = widgets.Dropdown(options=list(self.models), value=model, description="model")
        # ablation toggles and sampler sliders: the HapticWAM policy's PolicyConfig (zero_contact,
        # zero_acc, n_candidates, flow_steps); disabled for the expert and DP
        self.zero_contact = widgets.ToggleButton(value=False, description="zero contact package",
                                                 tooltip="ablation: sample with the contact package zeroed")
        self.zero_acc = widgets.ToggleButton(value=False, description="zero ACC input",
                                             tooltip="ablation: zero the ACC previous-package input")
        self.candidates = widgets.IntSlider(value=4, min=1, max=16, description="candidates")
        self.flow_steps = widgets.IntSlider(value=10, min=1, max=32, description="flow steps")
        # run / step / reset, a steps-per-run box (read when run is pressed) and a progress bar over
        # the episode's 10 Hz steps
        self.run_steps = widgets.BoundedIntText(value=run_steps, min=1, max=1000, description="steps/run")
        self.run_button = widgets.Button(description="run", icon="play", button_style="success")
        self.step_button = widgets.Button(description="step", icon="step-forward")
        self.reset_button = widgets.Button(description="reset", icon="refresh")
        self.progress = widgets.IntProgress(value=0, min=0, max=1, description="t = 0.0 s")
        self.info = widgets.HTML()
        self.plot = widgets.Image(format="png")

        self.session = LiveSession(self.server, task, int(seed), self.models[model], profile=profile)
        self._init_config_widgets()
        self._build_figure()
        self.progress.max = int(round(self.session.env.cfg.episode_seconds * 10))

        self.task.observe(self._on_task, names="value")
        self.seed.observe(self._on_seed, names="value")
        self.model.observe(self._on_model, names="value")
        for w in (self.zero_contact, self.zero_acc, self.candidates, self.flow_steps):
            w.observe(self._on_config, names="value")
        self.run_button.on_click(self._on_run)
        self.step_button.on_click(self._on_step)
        self.reset_button.on_click(self._on_reset)

        super().__init__([
            self.info,
            widgets.HBox([self.task, self.seed, self.model]),
            widgets.HBox([self.zero_contact, self.zero_acc, self.candidates, self.flow_steps]),
            widgets.HBox([self.run_button, self.step_button, self.reset_button, self.run_steps, self.progress]),
            self.plot,
        ])
        self.refresh()

    # --- policy settings ----------------------------------------------------------------------
    def _init_config_widgets(self) -> None:
        """Show the policy's own sampler settings and enable the config widgets for HapticWAM."""
        cfg = self.session.configure_policy()
        for w in (self.zero_contact, self.zero_acc, self.candidates, self.flow_steps):
            w.disabled = not cfg
        if cfg:
            # the sliders start at what the policy replans with (PolicyConfig.sampling)
            pol = self.session.policy
            self.candidates.value = int(getattr(pol, "n_candidates", cfg["n_candidates"]))
            self.flow_steps.value = int(getattr(pol, "flow_steps", cfg["flow_steps"]))
            self.session.configure_policy(zero_contact=bool(self.zero_contact.value),
                                          zero_acc=bool(self.zero_acc.value),
                                          n_candidates=int(self.candidates.value),
                                          flow_steps=int(self.flow_steps.value))

    def policy_config(self) -> dict:
        """The driven policy's ``PolicyConfig`` as a dict (``{}`` for the expert / DP)."""
        return self.session.configure_policy()

    # --- callbacks ----------------------------------------------------------------------------
    def _on_step(self, _=None) -> None:
        self.session.step()
        self.refresh()

    def _on_run(self, _=None) -> None:
        def after(session):
            self.progress.value = min(session.n_steps, self.progress.max)
            self.progress.description = f"t = {session.time:.1f} s"
            if session.n_steps % self.plot_every == 0:
                self.update_plot()
        self.session.run(int(self.run_steps.value), callback=after)
        self.refresh()

    def _on_reset(self, _=None) -> None:
        self.session.reset(int(self.seed.value))
        self.refresh()

    def _on_task(self, change=None) -> None:
        self.session.reset(int(self.seed.value), task=self.task.value)
        self.refresh()

    def _on_seed(self, change=None) -> None:
        self._on_reset()

    def _on_model(self, change=None) -> None:
        self.session.set_policy(self.models[self.model.value])
        self._init_config_widgets()
        self.refresh()

    def _on_config(self, change=None) -> None:
        self.session.configure_policy(zero_contact=bool(self.zero_contact.value), zero_acc=bool(self.zero_acc.value),
                                      n_candidates=int(self.candidates.value), flow_steps=int(self.flow_steps.value))

    # --- display ------------------------------------------------------------------------------
    def _build_figure(self) -> None:
        fig = Figure(figsize=PLOT_SIZE, dpi=PLOT_DPI, layout="constrained")
        ax_p, ax_f = fig.subplots(2, 1, sharex=True)
        self.prob_lines = [ax_p.plot([], [], color=np.asarray(c) / 255.0, label=name)[0]
                           for name, c in zip(schema.EVENTS, EVENT_COLORS)]
        ax_p.set_ylim(0.0, 1.0)
        ax_p.set_ylabel("p(event) at +1 s")
        ax_p.legend(loc="upper left", ncols=5, fontsize="small")
        self.pinch_lines = [ax_f.plot([], [], color=c, label=name)[0]
                            for name, c in (("left", "tab:purple"), ("right", "tab:cyan"))]
        ax_f.set_ylabel("pinch force fz (N)")
        ax_f.set_xlabel("t (s)")
        ax_f.legend(loc="upper left", fontsize="small")
        self.figure, self.axes = fig, (ax_p, ax_f)

    def update_plot(self) -> bytes:
        """Redraw the time series into the figure and the Image widget; returns the PNG bytes."""
        s = self.session.series.arrays()
        t = s["t"]
        for k, line in enumerate(self.prob_lines):
            line.set_data(t, s["event_probs"][:, k])
        for k, line in enumerate(self.pinch_lines):
            line.set_data(t, s["pinch"][:, k])
        ax_p, ax_f = self.axes
        hi = float(np.nanmax(s["pinch"])) if len(t) and np.isfinite(s["pinch"]).any() else 1.0
        ax_f.set_ylim(min(0.0, float(np.nanmin(s["pinch"])) if len(t) else 0.0), max(1.0, 1.1 * hi))
        ax_p.set_xlim(0.0, max(1.0, float(t[-1]) if len(t) else 1.0))
        ax_p.set_title(f"{self.session.task} seed {self.session.seed} · {self.session.policy_name}", fontsize="medium")
        buf = io.BytesIO()
        self.figure.savefig(buf, format="png")
        self.plot.value = buf.getvalue()
        return self.plot.value

    def refresh(self) -> None:
        """Progress bar, status line and plot from the session's current state."""
        s = self.session
        self.progress.value = min(s.n_steps, self.progress.max)
        self.progress.description = f"t = {s.time:.1f} s"
        done = " · <b>done</b>" if s.done else ""
        self.info.value = (f'Viser view: <a href="{self.url}" target="_blank">{self.url}</a> · '
                           f"{s.task} seed {s.seed} · {s.policy_name} · step {s.n_steps}{done}")
        self.update_plot()

    def shutdown(self) -> None:
        """Remove the session from the view, stop a server the panel started and close the widgets.

        (Not ``close``: ipywidgets calls ``close`` when a widget is garbage-collected.)"""
        from workbench.view import stop_server
        self.session.close()
        if self.owns_server:
            stop_server(self.server)
        self.close()


def panel(task: str = "waffles", seed: int = 101, model: Any = "expert",
          checkpoints: str | Path = "data_samples/checkpoints", server=None, **kwargs) -> WorkbenchPanel:
    """The control panel (an ``ipywidgets.VBox``; see the module docstring)."""
    return WorkbenchPanel(task, seed, model, checkpoints, server, **kwargs)
