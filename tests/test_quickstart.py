import json

import torch

from hapticwam import quickstart as qs


def _fake_stages(seen):
    def make(name):
        def fn(out, cfg):
            seen.append((name, torch.get_num_threads()))
            return {"ok": name}
        return fn
    return [(n, make(n)) for n in ("collect", "teacher", "evaluate")]


def test_stage_threads_policy():
    assert qs.stage_threads("collect", 4, env={}) == 1
    assert qs.stage_threads("teacher", 4, env={}) == 4
    assert qs.stage_threads("evaluate", 4, env={}) == 4                         # replanning: 2 threads are faster
    assert qs.stage_threads("collect", 4, env={"OMP_NUM_THREADS": "2"}) == 4    # the user's choice wins
    assert set(qs.ONE_THREAD_STAGES) <= {n for n, _ in qs.STAGES}


def test_quickstart_runs_stages_resumes_and_sums_every_run(tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    seen = []
    monkeypatch.setattr(qs, "STAGES", _fake_stages(seen))
    default = torch.get_num_threads()
    assert qs.quickstart(tmp_path, "ci", stages=["collect", "teacher"]) == 0
    assert seen == [("collect", 1), ("teacher", default)]
    assert torch.get_num_threads() == default                       # restored after each stage
    first = json.loads((tmp_path / "stages" / "teacher.json").read_text())
    assert first["ok"] == "teacher" and first["torch_threads"] == default and first["seconds"] >= 0
    assert qs.quickstart(tmp_path, "ci") == 0                       # resumes: only evaluate runs
    assert seen[2:] == [("evaluate", default)]
    summary = json.loads((tmp_path / "quickstart.json").read_text())
    assert set(summary["stage_s"]) == {"evaluate"}
    assert set(summary["stage_s_all_runs"]) == {"collect", "teacher", "evaluate"}
    assert summary["stage_s_total"] == sum(summary["stage_s_all_runs"].values())


def test_ladder_stages_train_profile_sized_rungs_and_evaluate_them_with_the_models(tmp_path, monkeypatch):
    import hapticwam.eval.ladder as ladder
    seen = {}
    monkeypatch.setattr(ladder, "prepare_rungs", lambda data, out, bc_train=None, rungs=(), **k:
                        seen.update(data=data, out=out, steps=bc_train.steps, rungs=rungs) or {})
    qs._stage_ladder_rungs(tmp_path, qs.get_profile("ci"))
    assert seen["steps"] == 50 and seen["rungs"] == ("replay", "bc_state", "bc_image")
    assert seen["data"] == tmp_path / "dataset" and seen["out"] == tmp_path / "ladder"
    models = qs._eval_models(tmp_path, qs.get_profile("ci"))
    assert {"teacher", "student", "action_only", "dp", "replay", "bc_state", "bc_image"} == set(models)
    # the main job's WAMs read the object locator: its rung 2 is BC through the same locator
    assert qs.ladder_rungs(qs.get_profile("quick")) == ("replay", "bc_state", "bc_locator")
    assert "bc_locator" in qs._eval_models(tmp_path, qs.get_profile("quick"))


def test_the_evaluated_wams_are_the_frozen_ones_with_their_readouts(tmp_path, monkeypatch):
    import hapticwam.train.readout as tr
    seen = []
    monkeypatch.setattr(tr, "train_readout", lambda model, data, out, config: seen.append(
        (model.name, data.name, out.name, config.readout.windows_per_episode, config.readout.steps)) or {})
    names = [n for n, _ in qs.STAGES]
    cfg = qs.get_profile("ci").override(["readout.steps=3"])          # --set reaches the readout stages
    for wam in ("teacher", "student", "action_only"):
        assert names.index(wam) < names.index(wam + "_readout") < names.index("evaluate")
        dict(qs.STAGES)[wam + "_readout"](tmp_path, cfg)
    assert names.index("teacher_readout") < names.index("rollouts")        # the teacher rolls out with it
    assert seen == [(w, "dataset", w + "_ro", 4, 3) for w in ("teacher", "student", "action_only")]
    models = qs._eval_models(tmp_path, qs.get_profile("ci").override(["dagger.rounds=0"]))
    assert all(models[w] == str(tmp_path / (w + "_ro")) for w in ("teacher", "student", "action_only"))
    models = qs._eval_models(tmp_path, qs.get_profile("ci").override(["dagger.rounds=2"]))   # the last round's
    assert all(models[w] == str(tmp_path / (w + "_dag2")) for w in ("teacher", "student", "action_only"))
    assert [n for n, _ in qs.STAGES].index("ladder_rungs") < [n for n, _ in qs.STAGES].index("evaluate") \
        < [n for n, _ in qs.STAGES].index("ladder")


def test_locator_stage_runs_only_for_profiles_whose_model_reads_one(tmp_path, monkeypatch):
    cfg = qs.get_profile("ci")
    assert not cfg.model.object_locator
    assert "skipped" in qs._stage_locator(tmp_path, cfg)
    seen = {}
    import dataclasses
    import hapticwam.train.locator as tl
    monkeypatch.setattr(tl, "train_locator", lambda data, out, tcfg: seen.update(data=data, out=out, steps=tcfg.steps) or {})
    std = qs.get_profile("standard")
    std = dataclasses.replace(std, model=dataclasses.replace(std.model, object_locator=True))
    qs._stage_locator(tmp_path, std)
    assert seen == {"data": tmp_path / "dataset", "out": tmp_path / "locator",
                    "steps": std.locator.steps}
    names = [n for n, _ in qs.STAGES]
    assert names.index("validate") < names.index("locator") < names.index("teacher")


def test_stage_marks_record_the_profile_and_another_profile_is_refused(tmp_path, monkeypatch):
    import pytest
    from hapticwam.errors import WorkbenchError
    seen = []
    monkeypatch.setattr(qs, "STAGES", _fake_stages(seen))
    assert qs.quickstart(tmp_path, "ci", stages=["collect"]) == 0
    assert json.loads((tmp_path / "stages" / "collect.json").read_text())["profile"] == "ci"
    with pytest.raises(WorkbenchError, match="stage collect ran with profile 'ci', this run uses 'quick'"):
        qs.quickstart(tmp_path, "quick")
    assert seen == [("collect", 1)]                                  # nothing ran on the wrong profile
    # a mark from before profiles were recorded is refused too (its profile is unknown)
    (tmp_path / "stages" / "collect.json").write_text(json.dumps({"seconds": 1.0}))
    with pytest.raises(WorkbenchError, match="profile None"):
        qs.quickstart(tmp_path, "ci")


def test_the_student_is_distilled_on_teacher_and_earlier_student_rollouts(tmp_path, monkeypatch):
    """The paper's student data: demonstrations, the teacher's rollouts and an earlier student's
    (distilled on demonstrations and teacher rollouts, then rolled out) -- for the deployed
    student and the action-only student alike."""
    import hapticwam.train.distill as td
    import hapticwam.policy.rollout as pr
    names = [n for n, _ in qs.STAGES]
    assert (names.index("teacher") < names.index("rollouts") < names.index("student_draft")
            < names.index("student_rollouts") < names.index("student") < names.index("action_only"))
    calls = []
    monkeypatch.setattr(td, "distill", lambda teacher, data, out, rollouts=(), **k:
                        calls.append((out.name, tuple(r.relative_to(tmp_path) for r in rollouts),
                                      k.get("action_only", False))) or {})
    rolled = []
    monkeypatch.setattr(pr, "rollout", lambda policy, task, seeds, out, **k:
                        rolled.append((policy.name, out.relative_to(tmp_path))) or {"success_rate": 0.0})
    cfg = qs.get_profile("ci")
    for stage in ("student_draft", "student_rollouts", "student", "action_only"):
        dict(qs.STAGES)[stage](tmp_path, cfg)
    from pathlib import Path
    teacher_ro, student_ro = Path("rollouts/teacher"), Path("rollouts/student_draft")
    assert calls == [("student_draft", (teacher_ro,), False), ("student", (teacher_ro, student_ro), False),
                     ("action_only", (teacher_ro, student_ro), True)]
    assert {p for p, _ in rolled} == {"student_draft"} and {o for _, o in rolled} == {student_ro}
    assert len(rolled) == 3                                          # one call per task
    rolled.clear()
    dict(qs.STAGES)["rollouts"](tmp_path, cfg)                        # the deployed teacher, with its readout
    assert {p for p, _ in rolled} == {"teacher_ro"} and {o for _, o in rolled} == {teacher_ro} and len(rolled) == 3


def test_dagger_rounds_roll_out_the_current_readout_and_refit_on_every_round_so_far(tmp_path, monkeypatch):
    """``dagger.rounds``: each round rolls the last readout out on its own starts, then refits the
    frozen WAM's readout on the demonstrations and every round's rollouts, grip relabelled, into
    ``<wam>_dag<r>``, seeded with the earlier readout's feature caches; the deployed WAM is the last."""
    import hapticwam.train.readout as tr
    import hapticwam.policy.rollout as pr
    names = [n for n, _ in qs.STAGES]
    for wam in ("teacher", "student", "action_only"):
        assert names.index(wam + "_readout") < names.index(wam + "_dagger") < names.index("evaluate")
    assert names.index("student_dagger") > names.index("action_only")      # the student data is unchanged
    rolled, fitted = [], []
    monkeypatch.setattr(pr, "rollout", lambda policy, task, seeds, out, **k:
                        rolled.append((policy.name, task, seeds[0], seeds[-1], out.name, k["config"].dagger.rounds))
                        or {"success_rate": 0.5})

    def fake_readout(model, data, out, tcfg, config, rollouts):
        fitted.append((model.name, out.name, tcfg.relabel_rollouts, [r.name for r in rollouts],
                       sorted(p.name for p in (out / "state").glob("*.npz"))))
        (out / "state").mkdir(parents=True, exist_ok=True)
        (out / "state" / f"features_rollouts{len(rollouts) - 1}.npz").write_bytes(b"r")
        return {"rollout_windows": 7}
    monkeypatch.setattr(tr, "train_readout", fake_readout)
    (tmp_path / "student_ro" / "state").mkdir(parents=True)
    (tmp_path / "student_ro" / "state" / "features_train.npz").write_bytes(b"demo")
    cfg = qs.get_profile("ci").override(["dagger.rounds=2", "dagger.seeds_per_task=3"])
    res = dict(qs.STAGES)["student_dagger"](tmp_path, cfg)
    assert [r[0] for r in rolled] == ["student_ro"] * 3 + ["student_dag1"] * 3
    assert {r[2:] for r in rolled} == {(6001, 6003, "student_dag1", 1), (7001, 7003, "student_dag2", 2)}
    assert fitted == [("student", "student_dag1", True, ["student_dag1"], ["features_train.npz"]),
                      ("student", "student_dag2", True, ["student_dag1", "student_dag2"],
                       ["features_rollouts0.npz", "features_train.npz"])]
    assert res["deployed"] == str(tmp_path / "student_dag2") == str(qs.deployed(tmp_path, cfg, "student"))
    assert [r["seeds"] for r in res["rounds"]] == ["6001-6003", "7001-7003"]
    off = qs.get_profile("ci").override(["dagger.rounds=0"])
    assert "skipped" in dict(qs.STAGES)["teacher_dagger"](tmp_path, off)
    assert qs.deployed(tmp_path, off, "teacher") == tmp_path / "teacher_ro"
