"""``hapticwam experiments``: the power note, the report from fabricated trials (counts, Wilson cells,
sign tests, the open question's conclusion), a tiny end-to-end run, and the command's errors."""
from __future__ import annotations

import csv
import json

import pytest
from scipy.stats import binomtest

from hapticwam.cli import main as cli_main
from hapticwam.configs import get_profile
from hapticwam.eval.ablate import SAMPLE_DATASET
from hapticwam.eval.experiments import detectable_difference, render_experiments, run_experiments

TASKS = ("waffles", "carton", "egg")
COLS = ["model", "condition", "task", "seed", "outcome_level", "success", "pinch_peak_n", "grasp_label", "cracked",
        "replan_ms_median"]


def test_detectable_difference_is_the_smallest_significant_split():
    assert detectable_difference(0) is None and detectable_difference(5) is None     # 5-0 gives p = 0.0625
    assert detectable_difference(6) == 6
    for n in (10, 20, 37, 50):
        d = detectable_difference(n)
        k = (n + d) // 2
        assert binomtest(k, n, 0.5).pvalue <= 0.05 < binomtest(k - 1, n, 0.5).pvalue


def _write(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLS)
        w.writeheader()
        w.writerows(rows)


def _row(model, task, seed, level, condition="intact"):
    return {"model": model, "condition": condition, "task": task, "seed": seed, "outcome_level": level,
            "success": level == 3, "pinch_peak_n": 5.0 if level else 0.0, "grasp_label": "clean",
            "cracked": False, "replan_ms_median": 30.0}


def test_the_report_counts_compares_and_concludes(tmp_path):
    # 10 starts per task: the student places 8, the teacher 5, the action-only student 8, DP 1
    placed = {"student": 8, "teacher": 5, "action_only": 8, "dp": 1}
    rows = [_row(m, t, s, 3 if i < k else 0) for m, k in placed.items() for t in TASKS
            for i, s in enumerate(range(101, 111))]
    _write(tmp_path / "eval" / "trials.csv", rows)
    abl = [_row("student", t, s, 3 if (c == "intact" and i < 8) or (c == "zero_acc" and i < 7) else 0, c)
           for c in ("intact", "zero_contact", "zero_acc") for t in TASKS for i, s in enumerate(range(101, 111))]
    _write(tmp_path / "ablation" / "trials.csv", abl)
    (tmp_path / "ablation" / "probe.json").write_text(json.dumps({"intact": 20.0, "zero_contact": 27.0,
                                                                   "zero_acc": 20.5, "no_move": 28.0}))
    models = {m: f"runs/{m}" for m in placed}
    res = render_experiments(tmp_path, models, command="hapticwam experiments --out X")
    comp = {(c["a"], c["b"]): c for c in res["comparisons"]}
    st = comp[("student", "teacher")]
    assert (st["shared_starts"], st["a_better"], st["b_better"], st["placed_a"], st["placed_b"]) == (30, 9, 0, 24, 15)
    assert st["p_value"] == pytest.approx(binomtest(9, 9).pvalue)
    assert (comp[("student", "action_only")]["a_better"], comp[("student", "action_only")]["b_better"]) == (0, 0)
    zc = comp[("student:zero_contact", "student:intact")]
    assert (zc["a_better"], zc["b_better"], zc["detectable_starts"]) == (0, 24, detectable_difference(24))
    md = (tmp_path / "report.md").read_text()
    assert "24/30, 80 % (63–90 %)" in md                        # the student pooled, Wilson 95 %
    assert "41/50 (82 %)" in md and "30/50 (60 %)" in md and "21/30 (70 %)" in md         # the paper's pooled figures beside ours
    assert "the two students are not told apart" in md and "hapticwam experiments --out X" in md
    assert "| 20.00 | 27.00 | 20.50 | 28.00 |" in md
    # force analysis: 8 placements per task at 5 N for the student, beside the paper's; F_ref over the 44 waffle / carton
    # placements of the four models (16 + 10 + 16 + 2)
    assert "F_ref = μ + 3s = 5.0 N over 44 waffle / carton placements" in md
    assert "5.0 ± 0.0 (8); paper 14.3 ± 3.6 (19)" in md
    with open(tmp_path / "comparisons.csv") as fh:
        assert len(list(csv.DictReader(fh))) == len(res["comparisons"]) == 5 + 2
    assert (tmp_path / "success.png").read_bytes()[:4] == b"\x89PNG"


def test_a_tiny_run_end_to_end(student_dir, tmp_path):
    out = tmp_path / "exp"
    res = run_experiments({"student": str(student_dir)}, out, data_dir=SAMPLE_DATASET,
                          seeds={t: [101] for t in TASKS}, config=get_profile("ci"), workers=1, progress=False)
    with open(out / "eval" / "trials.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 3
    with open(out / "ablation" / "trials.csv") as fh:
        assert sorted({r["condition"] for r in csv.DictReader(fh)}) == ["intact", "zero_acc", "zero_contact"]
    assert {c["a"] for c in res["comparisons"]} == {"student:zero_contact", "student:zero_acc"}
    assert "No action-only student was evaluated" in (out / "report.md").read_text()
    assert "Hidden physics (`sim.physics`): uniform" in (out / "report.md").read_text()
    again = run_experiments({"student": str(student_dir)}, out, data_dir=SAMPLE_DATASET,
                            seeds={t: [101] for t in TASKS}, config=get_profile("ci"), workers=1, progress=False)
    assert again["comparisons"] == res["comparisons"]          # resumed: every trial reused


def test_the_command_refuses_bad_roles_in_one_line(tmp_path, capsys):
    assert cli_main(["experiments", "--out", str(tmp_path / "x"), "--model", "oracle=runs/o"]) == 2
    assert "--model 'oracle=runs/o': expected ROLE=DIR with ROLE one of" in capsys.readouterr().err
    assert cli_main(["experiments", "--out", str(tmp_path / "x")]) == 2
    assert "give --model ROLE=DIR" in capsys.readouterr().err


def test_a_main_job_gives_its_deployed_wams_those_of_its_last_dagger_round(tmp_path):
    from hapticwam.eval.experiments import models_from_run
    run = tmp_path / "qs"
    for d in ("teacher_ro", "student_ro", "student_dag1", "student_dag2", "dp"):
        (run / d).mkdir(parents=True)
        (run / d / "config.json").write_text("{}")
    assert models_from_run(run) == {"student": str(run / "student_ro"), "teacher": str(run / "teacher_ro"),
                                    "dp": str(run / "dp")}                       # no recorded config: no rounds
    for rounds, want in ((0, "student_ro"), (2, "student_dag2")):
        cfg = get_profile("ci").override([f"dagger.rounds={rounds}"]).to_dict()
        (run / "resolved_config.json").write_text(json.dumps(cfg))
        got = models_from_run(run)
        assert got["student"] == str(run / want) and got["dp"] == str(run / "dp")
        assert ("teacher" in got) == (rounds == 0)                    # no teacher_dag2: not taken in its place


def test_the_command_refuses_a_main_job_trained_on_other_physics(student_dir, tmp_path, capsys):
    from hapticwam.train.readout import deployed_name
    run = tmp_path / "qs"
    student = run / deployed_name("student", get_profile("ci").dagger.rounds)
    student.mkdir(parents=True)
    for f in ("config.json", "weights.safetensors", "normalizers.json"):
        (student / f).write_bytes((student_dir / f).read_bytes())
    cfg = json.loads(json.dumps(get_profile("ci").override(["sim.physics=touch"]).to_dict()))
    (run / "resolved_config.json").write_text(json.dumps(cfg))
    assert cli_main(["experiments", "--out", str(tmp_path / "x"), "--from", str(run)]) == 2
    err = capsys.readouterr().err
    assert "its models were trained on sim.physics 'touch'" in err and "add --set sim.physics=touch" in err
    assert not (tmp_path / "x").exists()
