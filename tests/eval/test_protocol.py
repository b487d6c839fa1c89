"""The closed-loop protocol on the rig: a tiny random student and a tiny Diffusion Policy on one task
x two starts (ci profile, 3 s episode cap): trials.csv columns and rows, alternated launch order,
per-trial episode + records files, resume without re-running, render_report on the output, CLI."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from hapticwam.cli import main as cli_main
from hapticwam.data.episode import load_episode
from hapticwam.eval import protocol
from hapticwam.configs import EvalConfig, get_profile
from hapticwam.eval.trials import TRIAL_COLUMNS
from hapticwam.eval.protocol import (evaluate, launch_order,
                                     trial_stem)
from hapticwam.eval.report import render_report
from hapticwam.models.diffusion_policy import DiffusionPolicy, DPNormalizer, dp_config
from hapticwam.checkpoint import save_checkpoint

TASK, SEEDS = "egg", [101, 102]
BRIEF_COLUMNS = ("model", "condition", "task", "seed", "order", "outcome_level", "success", "pinch_peak_n",
                 "grasp_label", "cracked", "touched", "replan_ms_median", "replans", "duration")


def tiny_dp() -> DiffusionPolicy:
    torch.manual_seed(0)
    stats = {"action": {"min": [-0.004] * 3 + [-0.02] * 3 + [0.04], "max": [0.004] * 3 + [0.02] * 3 + [0.08]},
             "robot_state": {"min": [-1.0] * 16, "max": [1.0] * 16}, "wrench": {"min": [-5.0] * 6, "max": [5.0] * 6}}
    return DiffusionPolicy(dp_config("tiny"), DPNormalizer(stats)).eval()


@pytest.fixture(scope="module")
def ckpts(student_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpts")
    dp = tiny_dp()
    save_checkpoint(d / "dp", dp, "dp", dp.checkpoint_config(), dp.normalizers())
    return {"student": student_dir, "dp": d / "dp"}


@pytest.fixture(scope="module")
def first(ckpts, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    res = evaluate(ckpts, out, tasks=(TASK,), seeds={TASK: SEEDS}, profile="ci", progress=False)
    return out, res


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_eval_config_profiles_and_order_rule():
    paper = get_profile("paper").eval
    assert paper.seeds["waffles"] == tuple(range(101, 121)) and paper.seeds["egg"] == tuple(range(101, 111))
    assert paper.ablation_starts == 10 and paper.episode_seconds is None
    ci = get_profile("ci").eval
    assert all(len(v) <= 2 for v in ci.seeds.values()) and ci.episode_seconds <= 4.0
    assert launch_order(["a", "b", "c"], 0) == ["a", "b", "c"] and launch_order(["a", "b", "c"], 3) == ["c", "b", "a"]
    with pytest.raises(ValueError, match="unknown task"):
        EvalConfig(seeds={"towel": (1,)})
    with pytest.raises(ValueError, match="profile"):
        get_profile("huge")


def test_seeds_must_name_their_tasks(ckpts, tmp_path):
    """A plain list of seeds is refused (it used to fall back to the profile's starts unnoticed)."""
    with pytest.raises(ValueError, match="seeds must map each task"):
        evaluate({"dp": ckpts["dp"]}, tmp_path / "ev", tasks=["carton"], seeds=[101, 102],
                 profile="ci", progress=False)
    assert not (tmp_path / "ev" / "trials").exists() or not any((tmp_path / "ev" / "trials").iterdir())


def test_trials_csv_rows_columns_and_alternated_order(first):
    out, res = first
    rows = _csv(out / "trials.csv")
    assert set(BRIEF_COLUMNS) <= set(rows[0]) and list(rows[0]) == list(TRIAL_COLUMNS)
    assert len(rows) == 4 and res["ran"] == 4 and res["skipped"] == 0
    assert {(r["model"], int(r["seed"])) for r in rows} == {(m, s) for m in ("student", "dp") for s in SEEDS}
    assert {r["condition"] for r in rows} == {"intact"} and {r["task"] for r in rows} == {TASK}
    order = {(r["model"], int(r["seed"])): int(r["order"]) for r in rows}
    assert order == {("student", 101): 0, ("dp", 101): 1, ("dp", 102): 0, ("student", 102): 1}
    assert res["orders"][TASK] == {101: ["student/intact", "dp/intact"], 102: ["dp/intact", "student/intact"]}
    plan = json.loads((out / "evaluation.json").read_text())
    assert plan["orders"][TASK]["102"] == ["dp/intact", "student/intact"] and plan["kinds"]["dp"] == "dp"
    for r in rows:
        assert 0 <= int(r["outcome_level"]) <= 3
        # an episode runs to its cap unless the protective stop or a simulation instability ends it
        ended_early = r["protective_stop"] == "True" or r["sim_unstable"] == "True"
        assert float(r["duration"]) <= 3.0 + 1e-6 and (ended_early or float(r["duration"]) == pytest.approx(3.0))
        assert int(r["replans"]) >= 1 and float(r["replan_ms_median"]) > 0
        assert r["success"] in ("True", "False") and r["kind"] == r["model"]


def test_trial_files_hold_the_episode_and_replan_records(first, ckpts):
    out, res = first
    for s in res["rows"]:
        stem = trial_stem(s["model"], "intact", TASK, s["seed"])
        ep = load_episode(out / "trials" / f"{stem}.npz", validate=s["episode_error"] is None)
        assert ep.meta["source"] == "eval" and ep.meta["seed"] == s["seed"] and ep.meta["task"] == TASK
        assert ep.meta["eval"] == {"model": s["model"], "condition": "intact", "order": s["order"], "trial": stem}
        n_rows = 30 if not (s["protective_stop"] or s["sim_unstable"]) else len(ep.arrays["action/value"])
        assert ep.meta["outcome"]["level"] == s["outcome_level"] and len(ep.arrays["action/value"]) == n_rows <= 30
        doc = json.loads((out / "trials" / f"{stem}.records.json").read_text())
        assert doc["trial"] == stem and doc["n_replans"] == s["replans"] and len(doc["replan_ms"]) == s["replans"]
        if s["model"] == "student":
            recs = doc["records"]
            assert len(recs) == s["replans"] and recs[0]["first"]
            played = np.concatenate([np.asarray(r["chunk"], np.float32)[:r["playback"]] for r in recs])
            np.testing.assert_array_equal(ep.arrays["action/value"], played[:n_rows])
            assert doc["policy"]["config"]["flow_steps"] == 2          # the ci profile's override
        else:
            assert doc["policy"]["kind"] == "dp" and len(doc["records"]) == s["replans"]
            assert [r["index"] for r in doc["records"]] == list(range(s["replans"]))
        # diagnostics in every trial: phase reached, input monitor, distance from the expert's path
        diag = doc["diagnostics"]
        assert diag["phase"]["phase"] == s["phase"] and diag["inputs"]["n_flags"] == s["input_flags"]
        assert diag["inputs"]["replans_checked"] == s["replans"]
        assert len(diag["expert_path"]["dist_mm"]) == len(diag["expert_path"]["t"]) > 0


def test_rerun_skips_finished_trials_and_resumes_interrupted_ones(first, ckpts, monkeypatch):
    out, res = first
    files = sorted((out / "trials").iterdir())
    mtimes = {p.name: p.stat().st_mtime_ns for p in files}
    calls = []
    real = protocol.run_trial
    monkeypatch.setattr(protocol, "run_trial", lambda *a, **k: calls.append(a[1].name) or real(*a, **k))
    again = evaluate(ckpts, out, tasks=(TASK,), seeds={TASK: SEEDS}, profile="ci", progress=False)
    assert calls == [] and again["ran"] == 0 and again["skipped"] == 4
    assert {p.name: p.stat().st_mtime_ns for p in sorted((out / "trials").iterdir())} == mtimes
    assert [{k: r[k] for k in TRIAL_COLUMNS} for r in again["rows"]] == \
        [{k: r[k] for k in TRIAL_COLUMNS} for r in res["rows"]]
    # an interruption after the episode file but before the summary: exactly that trial runs again
    stem = trial_stem("dp", "intact", TASK, 102)
    (out / "trials" / f"{stem}.json").unlink()
    assert len(_csv(out / "trials.csv")) == 4
    resumed = evaluate(ckpts, out, tasks=(TASK,), seeds={TASK: SEEDS}, profile="ci", progress=False)
    assert calls == ["dp"] and resumed["ran"] == 1 and resumed["skipped"] == 3
    rows = _csv(out / "trials.csv")
    assert len(rows) == 4 and {int(r["order"]) for r in rows if r["model"] == "dp" and r["seed"] == "102"} == {0}
    # a finished trial recorded with another checkpoint under the same name is refused
    with pytest.raises(ValueError, match="recorded with checkpoint"):
        evaluate({"student": ckpts["dp"]}, out, tasks=(TASK,), seeds={TASK: SEEDS}, profile="ci", progress=False)
    # ... and so is one recorded on other hidden physics (nothing is rewritten)
    assert {r["physics"] for r in again["rows"]} == {"uniform"}
    with pytest.raises(ValueError, match="ran with sim.physics 'uniform', this evaluation asks for 'touch'"):
        evaluate(ckpts, out, tasks=(TASK,), seeds={TASK: SEEDS}, progress=False,
                 config=get_profile("ci").override(["sim.physics=touch"]))
    assert len(_csv(out / "trials.csv")) == 4


def test_render_report_and_cli_on_the_output(first, ckpts, capsys):
    out, _ = first
    rep = render_report(out)
    md = rep["report"].read_text()
    assert "Student (Ours)" in md and "Diffusion Policy" in md
    succ = {(r["model"], r["task"]): r for r in rep["success"]}
    assert succ[("student", TASK)]["trials"] == 2 and succ[("dp", TASK)]["trials"] == 2
    assert cli_main(["evaluate", "--model", f"student={ckpts['student']}", "--model", f"dp={ckpts['dp']}", "--tasks", TASK,
                 "--seeds", "101-102", "--profile", "ci", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "0 trials run, 4 already done" in text and "report.md" in text
    assert cli_main(["evaluate", "--model", str(ckpts["student"]), "--out", str(out)]) == 2
    assert "NAME=DIR" in capsys.readouterr().err
    assert cli_main(["evaluate", "--model", f"s={ckpts['student']}", "--tasks", "towel", "--out", str(out)]) == 2
    assert "unknown task" in capsys.readouterr().err
    with pytest.raises(ValueError, match="model name"):
        evaluate({"a__b": ckpts["student"]}, out, tasks=(TASK,), profile="ci", progress=False)


def test_workers_give_the_same_trial_files(first, ckpts, tmp_path):
    """Two worker processes run the starts side by side: every trial's summary (less its wall time),
    replan chunks and episode arrays equal the one-process run's; trials.csv the same but wall_s."""
    out, _ = first
    par = tmp_path / "par"
    res = evaluate(ckpts, par, tasks=(TASK,), seeds={TASK: SEEDS}, profile="ci", progress=False, workers=2)
    assert res["workers"] == 2 and res["ran"] == 4
    timing = {"wall_s", "replan_ms_median", "policy"}
    for p in sorted((out / "trials").glob("*.records.json")):
        stem = p.name[:-len(".records.json")]
        a, b = json.loads(p.read_text()), json.loads((par / "trials" / p.name).read_text())
        untimed = lambda recs: [{k: v for k, v in r.items() if "ms" not in k} for r in recs]   # noqa: E731
        assert a["records"] and untimed(a["records"]) == untimed(b["records"]), stem
        assert a["outcome"] == b["outcome"] and a["diagnostics"] == b["diagnostics"], stem
        sa, sb = (json.loads((d / "trials" / f"{stem}.json").read_text()) for d in (out, par))
        assert {k: v for k, v in sa.items() if k not in timing | {"ckpt"}} == \
            {k: v for k, v in sb.items() if k not in timing | {"ckpt"}}, stem
        ea = load_episode(out / "trials" / f"{stem}.npz").arrays
        eb = load_episode(par / "trials" / f"{stem}.npz").arrays
        assert sorted(ea) == sorted(eb), stem
        assert all(np.array_equal(ea[k], eb[k], equal_nan=ea[k].dtype.kind == "f") for k in ea), stem
    ca, cb = _csv(out / "trials.csv"), _csv(par / "trials.csv")
    assert [{k: v for k, v in r.items() if k not in timing} for r in ca] == \
        [{k: v for k, v in r.items() if k not in timing} for r in cb]
    with pytest.raises(ValueError, match="workers"):
        evaluate(ckpts, par, tasks=(TASK,), seeds={TASK: SEEDS}, profile="ci", progress=False, workers=0)


def test_policy_overrides_reach_the_trial_and_guard_resume(first, ckpts, tmp_path, capsys):
    """The policy section (``--policy FIELD=VALUE`` / ``--set policy.FIELD=VALUE``) sets the HapticWAM
    models' replanning settings; a directory recorded with other settings is refused on resume, and bad
    items fail by name."""
    out, _ = first
    config = get_profile("ci").override(["policy.n_execute=4", "policy.min_execute=2"])
    d = tmp_path / "n4"
    res = evaluate({"student": ckpts["student"]}, d, tasks=(TASK,), seeds={TASK: SEEDS[:1]}, progress=False,
                   config=config)
    plan = json.loads((d / "evaluation.json").read_text())
    assert plan["config"] == json.loads(json.dumps(config.to_dict()))            # the resolved config it ran
    summary = res["rows"][0]
    assert summary["policy"]["config"]["n_execute"] == 4 and summary["policy"]["config"]["min_execute"] == 2
    base = json.loads((out / "trials" / f"{trial_stem('student', 'intact', TASK, SEEDS[0])}.json").read_text())
    assert base["policy"]["config"]["n_execute"] == 8 and summary["replans"] > base["replans"]
    with pytest.raises(ValueError, match="policy settings"):
        evaluate({"student": ckpts["student"]}, d, tasks=(TASK,), seeds={TASK: SEEDS[:1]}, profile="ci",
                 progress=False)
    from hapticwam.errors import UsageError
    p = get_profile("ci").override(["policy.n_execute=4", "policy.veto=false", "policy.sigma_high=1"]).policy
    assert (p.n_execute, p.veto, p.sigma_high) == (4, False, 1.0) and isinstance(p.sigma_high, float)
    for bad, msg in (("policy.n_exec=4", "no field 'n_exec'"), ("policy.n_execute=four", "expects a int"),
                     ("policy.n_execute", "SECTION.FIELD=VALUE"), ("policy.veto=maybe", "expects a bool"),
                     ("policy.n_execute=99", "n_execute")):
        with pytest.raises(UsageError, match=msg):
            get_profile("ci").override([bad])
    assert cli_main(["evaluate", "--model", f"student={ckpts['student']}", "--policy", "bogus=1", "--out", str(d)]) == 2
    assert "no field 'bogus'" in capsys.readouterr().err


def test_workers_from_a_script_without_the_main_guard_fail_with_the_fix_named(ckpts, tmp_path):
    """Workers are spawned: a script calling evaluate(workers=2) at module level breaks its pool; the
    error says what to do instead of multiprocessing's BrokenProcessPool."""
    import subprocess
    import sys
    script = tmp_path / "no_guard.py"
    script.write_text(
        "from hapticwam.eval.protocol import evaluate\n"
        f"evaluate({{'student': {str(ckpts['student'])!r}}}, {str(tmp_path / 'out')!r}, tasks=({TASK!r},),\n"
        f"         seeds={{{TASK!r}: {SEEDS!r}}}, profile='ci', progress=False, workers=2)\n")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert r.returncode != 0
    # the script's own error names the fix (the interpreter may print resource-tracker warnings after it)
    last_error = [line for line in r.stderr.splitlines() if line.startswith("RuntimeError:")][-1:]
    assert last_error and "if __name__ == '__main__':" in last_error[0], r.stderr[-2000:]
