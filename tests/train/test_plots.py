"""Training-run figures and report tables from small hand-written metrics files."""
from __future__ import annotations

import json
import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from hapticwam.train import plots  # noqa: E402
from hapticwam.train.distill import HID_TERMS  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def write_jsonl(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + "\n")   # trailing blank line
    return path


@pytest.fixture
def teacher_metrics(tmp_path):
    recs = []
    for s in (2, 4, 6):
        r = {"step": s, "lr": 1e-4, "loss": 6.0 / s, "l_act": 1.0 / s, "l_con": float("nan") if s == 4 else 2.0,
             "acc_gate": 0.5, "grad_norm": 3.0}
        if s % 4 == 2:
            r.update({"eval/loss": 5.0 / s, "eval/l_act": 0.9 / s, "eval/l_con": 1.5})
        recs.append(r)
    return write_jsonl(tmp_path / "metrics.jsonl", recs)


def test_read_metrics_and_series(teacher_metrics):
    recs = plots.read_metrics(teacher_metrics)
    assert [r["step"] for r in recs] == [2, 4, 6]
    steps, vals = plots.series(recs, "eval/loss")
    assert steps.tolist() == [2, 6] and vals.tolist() == [2.5, 5.0 / 6]
    steps, vals = plots.series(recs, "l_con")
    assert math.isnan(vals[1])
    assert plots.loss_keys(recs) == ["loss", "l_act", "l_con"]


def test_plot_metrics_axes_and_curves(teacher_metrics):
    fig = plots.plot_metrics(teacher_metrics)
    assert len(fig.axes) == 3
    assert [len(ax.lines) for ax in fig.axes] == [2, 2, 2]                      # train + eval each
    fig = plots.plot_metrics(teacher_metrics, keys=["l_act", "grad_norm", "missing"])
    assert len(fig.axes) == 3
    assert len(fig.axes[1].lines) == 1 and len(fig.axes[2].lines) == 0
    with pytest.raises(ValueError, match="no loss terms"):
        plots.plot_metrics(teacher_metrics, keys=[])


def test_plot_hid_terms(tmp_path):
    recs = []
    for s in (2, 4):
        r = {"step": s, "loss": 3.0, **{k: 0.1 * s for k in HID_TERMS},
             "omega_min": 1.2, "omega_max": 2.0 if s == 2 else float("nan"), "omega_mean": 1.5,
             "teacher_sigma_bar": 1.0, "teacher_event_mass": 0.3}
        if s == 4:
            r.update({f"eval/hid/{k}": 0.2 for k in HID_TERMS})
            r.update({"eval/hid/omega_min": 1.1, "eval/hid/omega_max": 1.9, "eval/hid/omega_mean": 1.4})
        recs.append(r)
    fig = plots.plot_hid_terms(write_jsonl(tmp_path / "metrics.jsonl", recs))
    assert len(fig.axes) == 2 + len(HID_TERMS) == 10
    assert len(fig.axes[0].lines) == 1 + 3                                     # train mean + 3 eval markers
    assert len(fig.axes[1].lines) == 2
    assert all(len(ax.lines) == 2 for ax in fig.axes[2:])


def test_report_table_teacher_and_student():
    base = {"kind": "teacher", "profile": "ci", "steps": 12, "batch_size": 2, "params": {"trainable": 10},
            "val_loss": {"loss": {"initial": 7.0, "final": 6.0}, "l_act": {"initial": 1.5, "final": float("nan")}},
            "event": {"event_accuracy": 0.8, "event_majority_accuracy": 0.6},
            "action": {"action_mse_sampled": 2e-4, "action_mse_x0": 1e-4, "action_mse_repeat_last": 3e-5},
            "baselines": {"learning_works": False}}
    t = plots.report_table(base)
    assert "| loss | 7 | 6 |" in t and "| l_act | 1.5 | NaN |" in t
    assert "0.8 | 0.6 (majority)" in t and "learning_works = no" in t
    student = {**base, "kind": "student", "val_hid": {"l_traj": {"initial": 1.5, "final": 1.4}},
               "omega": {"val": {"min": 1.0, "mean": 1.5, "max": 2.0}}, "teacher_val": {"event_accuracy": 0.9}}
    s = plots.report_table(student)
    assert "| l_traj | 1.5 | 1.4 |" in s and "| val | 1 | 1.5 | 2 |" in s and "teacher:" in s
