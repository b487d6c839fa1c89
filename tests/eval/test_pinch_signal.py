"""What the pinch history says about the grip an object needs (hapticwam.eval.pinch_signal)."""
from pathlib import Path

import numpy as np
import pytest

from hapticwam.data.episode import load_episode
from hapticwam.eval.pinch_signal import (episode_pinch, episode_pinches, grip_window_rows, pinch_table, plot_grip_window,
                                         plot_pad_meeting, plot_pinch_signal,
                                         read_pinches_csv, write_pinches_csv)

DATA = Path(__file__).resolve().parents[2] / "data_samples" / "dataset"


def test_the_expert_demonstrations_pinch_and_close_slowly_into_it():
    pinches = episode_pinches(DATA, ticks=(1, 2))
    names = {p["name"] for p in pinches}
    assert len(pinches) >= 3 and {p["task"] for p in pinches} == {"waffles", "carton", "egg"}
    assert not any("failure" in n for n in names)                      # nominal episodes only
    for p in pinches:
        assert np.isfinite(p["log_target"]) and 0.0 < p["closing_mm_s"] < 50.0
        assert p["log_stiffness"][1] is not None and np.isfinite(p["log_stiffness"][1])
        # the expert turns the gripper to the object and meets it at its width
        assert p["yaw_err_deg"] < 3.0 and abs(p["touch_gap_mm"]) < 3.0 and p["press_lag_ticks"] >= 0


def test_a_gripper_turned_off_the_object_is_measured_in_degrees():
    ep = load_episode(sorted((DATA / "episodes").glob("carton_nominal_*.npz"))[0])
    base = episode_pinch(ep)
    a = dict(ep.arrays)
    turn = np.deg2rad(30.0)                      # the object's start turned by 30 degrees more
    q = a["object/quat"].astype(np.float64).copy()
    rz = np.array([np.cos(turn / 2), 0, 0, np.sin(turn / 2)])
    w1, x1, y1, z1 = rz
    w2, x2, y2, z2 = q.T
    q = np.stack([w1 * w2 - z1 * z2, w1 * x2 - z1 * y2, w1 * y2 + z1 * x2, w1 * z2 + z1 * w2], 1)
    a["object/quat"] = q.astype(np.float32)
    ep2 = type(ep)(a, ep.meta)
    assert abs(episode_pinch(ep2)["yaw_err_deg"] - 30.0) <= base["yaw_err_deg"] + 1e-3
    rows = pinch_table({"turned": [episode_pinch(ep2)], "as is": [base]}, ticks=(1,))
    assert {r["data"]: round(r["yaw_err_deg"]) for r in rows}["turned"] in (29, 30, 31)


def test_a_pinch_table_from_before_session_22_reads_without_how_the_pads_met(tmp_path):
    (tmp_path / "old.csv").write_text("data,task,name,log_target,closing_mm_s,log_stiffness_tick1\n"
                                      "demos,carton,e1,1.5,4.0,9.0\ndemos,carton,e2,1.6,4.2,9.5\n")
    back = read_pinches_csv(tmp_path / "old.csv")
    row = pinch_table(back, ticks=(1,))[0]
    assert row["episodes"] == 2 and row["yaw_err_deg"] is None and row["touch_gap_mm"] is None


def test_the_table_correlates_the_logs_per_dataset_and_task():
    def pinch(task, x, y):
        return {"task": task, "name": "e", "log_target": y, "closing_mm_s": 2.0, "log_stiffness": {1: x, 2: None}}
    xs = np.linspace(8.0, 12.0, 6)
    rows = pinch_table({"a": [pinch("carton", x, 0.5 * x - 3) for x in xs],
                        "b": [pinch("carton", x, 3 - 0.5 * x) for x in xs] + [pinch("egg", 9.0, 1.0)]}, ticks=(1, 2))
    by = {(r["data"], r["task"]): r for r in rows}
    assert by[("a", "carton")]["corr_tick1"] == pytest.approx(1.0)
    assert by[("b", "carton")]["corr_tick1"] == pytest.approx(-1.0)
    assert by[("a", "carton")]["n_tick2"] == 0 and by[("a", "carton")]["corr_tick2"] is None
    assert by[("b", "egg")]["episodes"] == 1 and by[("b", "egg")]["corr_tick1"] is None   # too few
    fig = plot_pinch_signal({"a": [pinch("carton", x, 0.5 * x) for x in xs]})
    assert len(fig.axes) == 1 and "r=1.00" in fig.axes[0].get_legend().get_texts()[0].get_text()


def test_an_episode_without_the_hidden_grip_is_named():
    ep = load_episode(sorted((DATA / "episodes").glob("egg_nominal_*.npz"))[0])
    ep.meta = {**ep.meta, "hidden": {}}
    with pytest.raises(ValueError, match="meta.hidden must hold min_grip_n and crush_n"):
        episode_pinch(ep)


def test_the_pinches_round_trip_through_their_csv_and_a_foreign_file_is_named(tmp_path):
    pinches = {"demos": episode_pinches(DATA, ticks=(1, 2))}
    pinches["demos"][0]["log_stiffness"][2] = None
    back = read_pinches_csv(write_pinches_csv(pinches, tmp_path / "p.csv"))
    assert list(back) == ["demos"] and len(back["demos"]) == len(pinches["demos"])
    assert back["demos"][0]["log_stiffness"][2] is None
    assert back["demos"][0]["yaw_err_deg"] == pytest.approx(pinches["demos"][0]["yaw_err_deg"], rel=1e-6)
    assert back["demos"][0]["press_lag_ticks"] == pinches["demos"][0]["press_lag_ticks"]
    for a, b in zip(pinches["demos"], back["demos"]):
        assert a["name"] == b["name"] and b["log_target"] == pytest.approx(a["log_target"], rel=1e-5)
    assert pinch_table(back, ticks=(1,))[0]["corr_tick1"] == pytest.approx(pinch_table(pinches, ticks=(1,))[0]["corr_tick1"],
                                                                           rel=1e-4)
    (tmp_path / "bad.csv").write_text("data,task\nx,carton\n")
    with pytest.raises(ValueError, match="bad.csv: not a pinch table"):
        read_pinches_csv(tmp_path / "bad.csv")


def test_the_pad_meeting_plot_shows_each_datasets_medians():
    pinches = {"demos": episode_pinches(DATA, ticks=(1,)), "old": [{"task": "carton", "name": "e", "log_target": 1.0,
                                                                 "closing_mm_s": 2.0, "log_stiffness": {1: 9.0}}]}
    fig = plot_pad_meeting(pinches, tasks=("carton", "waffles"))
    assert len(fig.axes) == 2
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert len(texts) == 1 and texts[0].startswith("demos (n=")     # a row without the meeting columns is left out


def test_the_grip_window_puts_each_trial_beside_its_starts_hidden_forces():
    """grip_window_rows / plot_grip_window (README, *Session 23*): the start's holding and crushing
    forces come from the seed (as the rig draws them), the end from the trial's outcome (CSV strings too)."""
    from hapticwam.sim.tasks import sample_task
    trials = [{"model": "a", "task": "egg", "seed": 201, "pinch_peak_n": "5.0", "success": "False", "cracked": "True",
               "grasp_label": "over_grasp"},
              {"model": "a", "task": "egg", "seed": 202, "pinch_peak_n": 2.0, "success": True, "grasp_label": "clean"},
              {"model": "b", "task": "egg", "seed": 201, "pinch_peak_n": 1.0, "success": False, "grasp_label": "under_grasp"},
              {"model": "a", "task": "carton", "seed": 201, "pinch_peak_n": 3.0, "success": True}]
    rows = grip_window_rows(trials, "egg")
    assert [(r["model"], r["end"]) for r in rows] == [("a", "damaged"), ("a", "placed"), ("b", "slipped")]
    hp = sample_task("egg", 201)[0]
    assert rows[0]["min_grip_n"] == pytest.approx(hp.min_grip_n) and rows[0]["crush_n"] == pytest.approx(hp.crush_n)
    assert rows[0]["crush_n"] != rows[1]["crush_n"] and rows[0]["peak_n"] == 5.0
    assert grip_window_rows(trials, "egg", physics="touch")[0]["crush_n"] == pytest.approx(
        sample_task("egg", 201, "touch")[0].crush_n)
    fig = plot_grip_window(trials, ["a", "b"], "egg", fixed_n=2.9)
    assert [ax.get_title() for ax in fig.axes] == ["a: 1/2 eggs placed", "b: 0/1 eggs placed"]
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["placed (1)", "damaged (1)"]
