"""Closed-loop diagnostics on hand-made trials: the phase reached, the grasp attempt and the
tracking slope that tells a policy following the object from one closing at a fixed spot."""
import numpy as np
import pytest

from hapticwam.eval.diagnostics import ENDINGS, grasp_attempt, phase_reached, tracking_slope, trial_ending


def _arrays(ap, tcp_xy=(0.30, -0.14), obj=(0.31, -0.15, 0.02)):
    n = len(ap)
    return {"robot/t": np.arange(n) * 0.008, "robot/gripper": np.asarray(ap, np.float32)[:, None],
            "robot/ee_pos": np.tile([*tcp_xy, 0.05], (n, 1)).astype(np.float32),
            "object/pos": np.tile(obj, (n, 1)).astype(np.float32)}


def test_grasp_attempt_is_the_first_closing_by_a_centimetre():
    ap = [0.04] * 5 + [0.08] * 5 + [0.075, 0.069, 0.05]       # opens, then closes: 0.069 is 11 mm below 0.08
    a = _arrays(ap)
    g = grasp_attempt(a)
    assert g["t"] == pytest.approx(11 * 0.008)
    assert g["err_xy_mm"] == pytest.approx(1e3 * np.hypot(0.01, 0.01), rel=1e-4)
    assert g["err_mm"] > g["err_xy_mm"]
    assert grasp_attempt(_arrays([0.04, 0.08, 0.075, 0.08])) is None    # never closes by 1 cm


def test_tracking_slope_tells_following_from_ignoring():
    rng = np.random.default_rng(0)
    obj = rng.uniform(-0.03, 0.03, (20, 2))
    assert tracking_slope(obj + 0.002 * rng.normal(size=(20, 2)), obj) == pytest.approx(1.0, abs=0.1)
    assert abs(tracking_slope(np.tile([0.3, -0.12], (20, 1)) + 0.002 * rng.normal(size=(20, 2)), obj)) < 0.15
    assert tracking_slope(obj[:2], obj[:2]) is None


def test_phase_reached_counts_furthest_phase():
    a = _arrays([0.08] * 4, tcp_xy=(0.31, -0.15))
    ph = phase_reached(a, {"touched": True, "level": 0, "lifted": False, "success": False})
    assert ph["phase"] == "touched" and ph["approached"]


@pytest.mark.parametrize("row,ending", [
    (dict(success=True, protective_stop=False, cracked=False, phase="placed"), "placed"),
    (dict(success="False", protective_stop="True", cracked="False", phase="touched"), "protective stop"),
    (dict(success=False, protective_stop=False, cracked=True, phase="lifted"), "cracked"),
    (dict(success=False, protective_stop=False, cracked=False, phase="lifted"), "held, not placed"),
    # placed in the bin but crushed (not a success): it was held, not "never touched"
    (dict(success="False", protective_stop="False", cracked="False", phase="placed"), "held, not placed"),
    (dict(success=False, protective_stop=False, cracked=False, phase="touched"), "touched, never held"),
    (dict(success=False, protective_stop=False, cracked=False, phase="approached"), "never touched"),
])
def test_trial_ending_reads_the_summary_row_booleans_or_csv_strings(row, ending):
    assert trial_ending(row) == ending and ending in ENDINGS


def test_plot_trial_endings_stacks_every_trial_of_a_task():
    from hapticwam.eval.ladder import plot_trial_endings
    rows = ([dict(task="carton", success=True, phase="placed")] * 3
            + [dict(task="carton", success=False, phase="touched")] * 2 + [dict(task="egg", success=False, phase="none")])
    fig = plot_trial_endings([("a", rows), ("b", rows[:1])], tasks=("carton", "egg"), starts_per_task=5)
    ax_carton, ax_egg = fig.axes
    widths = [p.get_width() for p in ax_carton.patches]
    assert sum(widths) == 6 and sorted(w for w in widths if w) == [1, 2, 3]   # a: 3 placed + 2 touched; b: 1
    assert sum(p.get_width() for p in ax_egg.patches) == 1
    assert [t.get_text() for t in fig.legends[0].get_texts()] == list(ENDINGS)
