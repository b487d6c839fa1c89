"""``hapticwam study touch``: the fixed image-chosen grip against the force-aware expert, on the seeds given."""
import json

from hapticwam import cli


def test_study_touch_runs_on_the_seeds_it_is_given_and_prints_them(tmp_path, capsys):
    out = tmp_path / "touch.json"
    assert cli.main(["study", "touch", "--tasks", "carton", "--seeds", "131,133", "--calib-seeds", "7-8",
                     "--workers", "1", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "fixed grip tuned on seeds 7-8, tested on seeds 131,133" in text
    (res,) = json.loads(out.read_text())
    assert res["task"] == "carton" and res["test_seeds"] == [131, 133] and res["calibration_seeds"] == [7, 8]
    assert res["trials"] == 2 and len(res["expert_pinch_peak_n"]) == 2
    assert all(c["trials"] == 2 for c in res["calibration"].values())
    assert f"carton    {res['expert_successes']}/2" in text
    lab = res["fixed_failure_labels"]
    assert sum(lab.values()) == 2 - res["fixed_successes"]
    row = next(ln for ln in text.splitlines() if ln.startswith("carton "))
    assert row.endswith(f"{lab['over_grasp']} / {lab['under_grasp']}")


def test_study_expert_measures_the_touch_physics_when_asked(tmp_path, capsys):
    out = tmp_path / "expert.json"
    assert cli.main(["study", "expert", "--tasks", "egg", "--seeds", "101", "--workers", "1",
                     "--set", "sim.physics=touch", "--json", str(out)]) == 0
    assert "(physics 'touch')" in capsys.readouterr().out
    (res,) = json.loads(out.read_text())
    from hapticwam.sim.tasks import sample_task
    assert res["physics"] == "touch"
    assert res["episodes"][0]["crush_n"] == sample_task("egg", 101, "touch")[0].crush_n


def test_best_fixed_force_and_the_window_figure():
    import numpy as np
    from hapticwam.sim import studies
    w = np.array([[1.0, 2.0], [1.2, 2.5], [5.0, 10.0]])
    f, share = studies.best_fixed_force(w, margin=1.0)
    assert 1.2 <= f <= 2.0 and share == 2 / 3
    assert studies.best_fixed_force(w, margin=1.5)[1] == 2 / 3
    assert studies.best_fixed_force(w, margin=2.2)[1] == 0.0          # no window is 2.2x its minimum wide
    # the touch physics leaves a fixed force far fewer of the 50 starts than the uniform one
    share = {ph: [studies.best_fixed_force(studies.pinch_window(t, range(101, 151), ph))[1] for t in ("waffles", "egg")]
             for ph in ("uniform", "touch")}
    assert max(share["touch"]) < 0.45 < min(share["uniform"])
    fig = studies.grip_window_figure(tasks=("egg",), seeds=range(101, 111))
    assert len(fig.axes) == 2 and "physics 'touch'" in fig.axes[1].get_title()
