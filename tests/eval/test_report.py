"""The evaluation report rendered from the paper-count fixture."""
from __future__ import annotations

import csv
from collections import Counter
from pathlib import Path

import pytest

from hapticwam.cli import main as cli_main
from hapticwam.eval.fixtures import MODELS, PAPER_PROBE, fixture_force_reference, paper_trials, write_fixture
from hapticwam.eval.report import REQUIRED_COLUMNS, TrialsError, read_trials, render_report


def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    d = write_fixture(tmp_path_factory.mktemp("eval"), zero_acc=True)
    return d, render_report(d)


def test_fixture_reproduces_paper_counts():
    rows = paper_trials()
    placed = Counter((r["model"], r["task"]) for r in rows if r["condition"] == "intact" and r["success"])
    trials = Counter((r["model"], r["task"]) for r in rows if r["condition"] == "intact")
    assert placed == {("teacher", "waffles"): 14, ("teacher", "carton"): 12, ("teacher", "egg"): 4,
                      ("student", "waffles"): 19, ("student", "carton"): 17, ("student", "egg"): 5,
                      ("dp", "waffles"): 2, ("dp", "carton"): 3, ("dp", "egg"): 4}
    assert all(trials[(m, t)] == (10 if t == "egg" else 20) for m in MODELS for t in ("waffles", "carton", "egg"))
    assert paper_trials() == rows                                   # deterministic
    assert {r["condition"] for r in rows} == {"intact", "zero_contact"}
    # the recorded labels agree with the paper rule at the fixture's own F_ref
    assert fixture_force_reference(rows) == pytest.approx(24.7, abs=0.05)


def test_report_markdown_has_paper_cells(rendered):
    d, res = rendered
    md = (d / "report.md").read_text()
    for s in ("95% (19/20)", "85% (17/20)", "50% (5/10)", "70% (14/20)", "10% (2/20)", "82% (41/50)",
              "76.4–99.1", "64.0–94.8", "23.7–76.3", "70% (21/30)", "13.3% (4/30)", "−56.7 percentage points",
              "16.7 ± 4.7", "| 14.1 | 1 |", "22.31", "28.20", "π0.5 is not evaluated"):
        assert s in md, s
    assert res["report"] == d / "report.md"
    assert res["f_ref_samples"] == 63 and res["f_ref"] == pytest.approx(fixture_force_reference(paper_trials()))


def test_success_and_sign_test_csvs(rendered):
    d, _ = rendered
    succ = _csv(d / "success.csv")
    assert len(succ) == 3 * 5                                        # 3 tasks + pooled + per-task mean
    s = {(r["model"], r["task"]): r for r in succ}
    assert (s[("student", "waffles")]["successes"], s[("student", "waffles")]["trials"]) == ("19", "20")
    assert s[("student", "waffles")]["wilson"] == "76.4–99.1"
    assert float(s[("student", "per_task_mean")]["rate_pct"]) == pytest.approx(76.667, abs=1e-3)
    assert s[("teacher", "pooled")]["cell"] == "60% (30/50)"

    sign = {(r["task"], r["model_a"], r["model_b"]): r for r in _csv(d / "sign_tests.csv")}
    assert len(sign) == 9
    p = {k: float(v["p_value"]) for k, v in sign.items()}
    assert p[("waffles", "student", "teacher")] == pytest.approx(0.0625)
    assert p[("carton", "student", "teacher")] == pytest.approx(0.125)
    assert p[("egg", "student", "teacher")] == pytest.approx(1.0)
    assert p[("waffles", "student", "dp")] < 1e-3 and p[("carton", "student", "dp")] < 1e-3
    assert p[("egg", "student", "dp")] == pytest.approx(0.6875)
    assert sign[("waffles", "student", "teacher")]["n_pos"] == "5" and sign[("waffles", "student", "teacher")]["n_neg"] == "0"


def test_force_and_grasp_csvs(rendered):
    d, _ = rendered
    force = {(r["model"], r["task"]): r for r in _csv(d / "force.csv")}
    assert len(force) == 9
    samples = {k: int(v["samples"]) for k, v in force.items()}
    assert samples == {("teacher", "waffles"): 13, ("teacher", "carton"): 12, ("teacher", "egg"): 5,
                       ("student", "waffles"): 19, ("student", "carton"): 16, ("student", "egg"): 6,
                       ("dp", "waffles"): 1, ("dp", "carton"): 2, ("dp", "egg"): 4}
    assert float(force[("teacher", "waffles")]["mean_n"]) == pytest.approx(16.7, abs=0.01)
    assert float(force[("teacher", "waffles")]["sd_n"]) == pytest.approx(4.7, abs=0.01)
    assert force[("dp", "carton")]["cell"] == "10.1"                 # mean only for two samples

    g = {(r["model"], r["task"]): r for r in _csv(d / "grasp.csv") if r["condition"] == "intact"}
    under = {m: tuple(int(g[(m, t)]["under_grasp"]) for t in ("waffles", "carton", "egg")) for m in MODELS}
    assert under == {"teacher": (5, 1, 2), "student": (0, 2, 1), "dp": (10, 1, 1)}
    wc_exceed = {m: sum(int(g[(m, t)]["exceedances"]) for t in ("waffles", "carton")) for m in MODELS}
    assert wc_exceed == {"teacher": 2, "student": 0, "dp": 0}
    assert int(g[("teacher", "waffles")]["exceedances"]) == 2
    assert {m: int(g[(m, "egg")]["cracked"]) for m in MODELS} == {"teacher": 0, "student": 0, "dp": 2}
    assert all(g[k]["over_grasp"] == g[k]["recorded_over_grasp"] for k in g)


def test_ablation_and_probe_csvs(rendered):
    d, _ = rendered
    abl = {(r["task"], r["condition"]): r for r in _csv(d / "ablation.csv")}
    assert {k: abl[k]["cell"] for k in abl if k[1] != "zero_acc"} == {
        ("waffles", "intact"): "90% (9/10)", ("waffles", "zero_contact"): "10% (1/10)",
        ("carton", "intact"): "70% (7/10)", ("carton", "zero_contact"): "30% (3/10)",
        ("egg", "intact"): "50% (5/10)", ("egg", "zero_contact"): "0% (0/10)",
        ("all", "intact"): "70% (21/30)", ("all", "zero_contact"): "13.3% (4/30)"}
    assert ("all", "zero_acc") in abl
    probe = {r["condition"]: float(r["endpoint_error_mm"]) for r in _csv(d / "probe.csv")}
    assert probe == PAPER_PROBE


def test_plots_exist_and_writes_are_atomic(rendered):
    d, res = rendered
    for name in ("success.png", "force.png", "ablation.png"):
        data = (d / name).read_bytes()
        assert len(data) > 5000 and data[:8] == b"\x89PNG\r\n\x1a\n", name
    assert not [p for p in d.iterdir() if ".tmp-" in p.name]
    assert all(Path(p).is_file() for p in res["files"].values())


def test_report_into_separate_out_dir_without_ablation(tmp_path):
    rows = [r for r in paper_trials() if r["condition"] == "intact"]
    src = tmp_path / "eval"
    src.mkdir()
    from hapticwam.eval.report import write_trials_csv
    write_trials_csv(rows, src / "trials.csv")
    res = render_report(src, tmp_path / "out")
    assert (tmp_path / "out" / "report.md").is_file() and not (src / "report.md").exists()
    assert res["ablation"] == [] and res["probe"] is None and "ablation_png" not in res["files"]
    assert "No ablation trials" in (tmp_path / "out" / "report.md").read_text()


def test_missing_column_names_file_and_column(tmp_path, capsys):
    d = write_fixture(tmp_path, probe=False)
    lines = (d / "trials.csv").read_text().splitlines()
    header = lines[0].split(",")
    i = header.index("pinch_peak_n")
    (d / "trials.csv").write_text("\n".join(",".join(c for j, c in enumerate(l.split(",")) if j != i)
                                            for l in lines) + "\n")
    with pytest.raises(TrialsError, match=r"trials\.csv.*missing required column 'pinch_peak_n'"):
        render_report(d)
    assert cli_main(["report", str(d)]) == 2
    err = capsys.readouterr().err
    assert str(d / "trials.csv") in err and "pinch_peak_n" in err


def test_bad_value_names_column_and_line(tmp_path):
    d = write_fixture(tmp_path, probe=False)
    lines = (d / "trials.csv").read_text().splitlines()
    i = lines[0].split(",").index("outcome_level")
    cells = lines[3].split(",")
    cells[i] = "7"
    lines[3] = ",".join(cells)
    (d / "trials.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(TrialsError, match=r"'outcome_level', line 4"):
        read_trials(d / "trials.csv")
    with pytest.raises(TrialsError, match="no such file"):
        read_trials(tmp_path / "nope.csv")
    assert set(REQUIRED_COLUMNS) <= set(lines[0].split(","))


def test_evaluation_without_placements_leaves_f_ref_undefined(tmp_path, capsys):
    (tmp_path / "trials.csv").write_text(
        ",".join(REQUIRED_COLUMNS) + "\n"
        "student,egg,101,0,False,0.0,clean,False,\n"
        "student,egg,102,1,False,4.0,under_grasp,False,\n"
        "student,waffles,101,2,False,31.0,clean,False,70\n")
    res = render_report(tmp_path)
    assert res["f_ref"] != res["f_ref"] and res["f_ref_samples"] == 0          # NaN
    g = {r["task"]: r for r in res["grasp"]}
    assert (g["waffles"]["over_grasp"], g["egg"]["under_grasp"]) == (0, 1)
    assert "F_ref: not defined" in (tmp_path / "report.md").read_text()
    assert cli_main(["report", str(tmp_path)]) == 0 and "F_ref undefined" in capsys.readouterr().out


def test_diagnostics_section_from_trial_columns(tmp_path):
    """Trials recorded with diagnostics (phase, input flags, expert distance) get their own table."""
    from hapticwam.eval.report import write_trials_csv
    rows = [r for r in paper_trials() if r["condition"] == "intact" and r["model"] == "dp"]
    for i, r in enumerate(rows):
        r["phase"] = "placed" if r["success"] else ("touched" if i % 2 else "approached")
        r["input_flags"] = i % 3
        r["expert_dist_mm"] = 10.0
    src = tmp_path / "ev"
    src.mkdir()
    write_trials_csv(rows, src / "trials.csv")
    md = Path(render_report(src)["report"]).read_text()
    assert "## Closed-loop diagnostics" in md
    n = len(rows)
    flagged = sum(r["input_flags"] > 0 for r in rows)
    assert f"| Diffusion Policy | 100% |" in md and f"{flagged}/{n} |" in md
    rows[0]["phase"] = "flying"
    write_trials_csv(rows, src / "trials.csv")
    with pytest.raises(TrialsError, match="column 'phase', line 2"):
        read_trials(src / "trials.csv")
