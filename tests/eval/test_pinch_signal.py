"""What the pinch history says about the grip an object needs (hapticwam.eval.pinch_signal)."""
from pathlib import Path

import numpy as np
import pytest

from hapticwam.data.episode import load_episode
from hapticwam.eval.pinch_signal import (episode_pinch, episode_pinches, pinch_table, plot_pinch_signal,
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
    for a, b in zip(pinches["demos"], back["demos"]):
        assert a["name"] == b["name"] and b["log_target"] == pytest.approx(a["log_target"], rel=1e-5)
    assert pinch_table(back, ticks=(1,))[0]["corr_tick1"] == pytest.approx(pinch_table(pinches, ticks=(1,))[0]["corr_tick1"],
                                                                           rel=1e-4)
    (tmp_path / "bad.csv").write_text("data,task\nx,carton\n")
    with pytest.raises(ValueError, match="bad.csv: not a pinch table"):
        read_pinches_csv(tmp_path / "bad.csv")
