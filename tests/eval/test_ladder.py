"""The learning ladder end to end on tiny sizes: rungs trained, evaluated, tabled."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from hapticwam.eval.ladder import COLUMNS, ladder_table, run_ladder
from hapticwam.train.bc import BCTrainConfig
from hapticwam.train.locator import LocatorTrainConfig

DATA = Path(__file__).resolve().parents[2] / "data_samples" / "dataset"
LOC = LocatorTrainConfig(steps=3, batch_size=4, max_episodes=1, start_frames=2)
RUNG_NAMES = {"replay", "bc_state", "bc_image", "bc_locator"}


@pytest.fixture(scope="module")
def ladder(tmp_path_factory):
    out = tmp_path_factory.mktemp("ladder")
    res = run_ladder(DATA, out, tasks=["carton"], seeds=[101], episode_seconds=14.0,
                     bc_train=BCTrainConfig(steps=20), progress=False, locator_train=LOC)
    return out, res


def test_every_rung_runs_and_the_replay_rung_places(ladder):
    out, res = ladder
    pooled = {r["model"]: r for r in res["table"] if r["task"] == "pooled"}
    assert set(pooled) == RUNG_NAMES
    assert [pooled[m]["rung"] for m in ("replay", "bc_state", "bc_image", "bc_locator")] == [0, 1, 2, 2]
    assert (out / "locator" / "config.json").is_file()          # trained here when none is given
    from hapticwam.checkpoint import read_checkpoint_config
    # rung 2's locator reads the episode's first frame (the object at rest, unoccluded)
    assert read_checkpoint_config(out / "bc_locator", "bc_locator")["config"]["model"]["locator_frame"] == "start"
    # rung 0: the expert's rows replayed from its own start place what the expert placed
    assert pooled["replay"]["placed"] == pooled["replay"]["expert_placed"] == 1
    assert pooled["replay"]["reached_placed"] == 1.0 and pooled["replay"]["expert_dist_mm"] < 1.0
    assert pooled["replay"]["grasp_err_mm"] < 10.0          # the expert closes over the object
    for r in res["table"]:
        assert 0.0 <= r["ci_low"] <= r["success_rate"] <= r["ci_high"] <= 1.0


def test_report_csv_plot_and_resume(ladder):
    out, res = ladder
    text = (out / "report.md").read_text()
    assert "| 0 | replay | carton | 1/1" in text and "ladder.png" in text
    rows = list(csv.DictReader((out / "ladder.csv").open()))
    assert tuple(rows[0]) == COLUMNS and len(rows) == len(res["table"])
    assert (out / "ladder.png").stat().st_size > 1000
    assert json.loads((out / "ladder.json").read_text())["rungs"].keys() == RUNG_NAMES
    again = run_ladder(DATA, out, tasks=["carton"], seeds=[101], episode_seconds=14.0,
                       bc_train=BCTrainConfig(steps=20), progress=False, locator_train=LOC)
    assert again["eval"]["ran"] == 0 and again["eval"]["skipped"] == 4


def test_bc_refuses_a_different_run_in_the_same_directory(ladder):
    from hapticwam.checkpoint import CheckpointError
    out, _ = ladder
    with pytest.raises(CheckpointError, match="another config or dataset"):
        run_ladder(DATA, out, tasks=["carton"], seeds=[101], bc_train=BCTrainConfig(steps=21), progress=False,
                   locator_train=LOC)


def test_table_counts_phases_cumulatively():
    rows = [{"model": "bc_state", "task": "egg", "seed": 1, "success": False, "phase": "touched",
             "expert_dist_mm": 10.0, "input_flags": 2},
            {"model": "bc_state", "task": "egg", "seed": 2, "success": True, "phase": "placed",
             "expert_dist_mm": 30.0, "input_flags": 0}]
    t = {r["task"]: r for r in ladder_table(rows, {("egg", 1): True, ("egg", 2): True})}
    assert t["egg"]["reached_approached"] == 1.0 and t["egg"]["reached_touched"] == 1.0
    assert t["egg"]["reached_grasped"] == 0.5 and t["egg"]["expert_dist_mm"] == 20.0
    assert t["egg"]["input_flags"] == 2 and t["egg"]["flagged_trials"] == 1 and t["egg"]["expert_placed"] == 2


def test_table_reports_grasp_error_and_tracking():
    rng = np.random.default_rng(1)
    rows = []
    for i in range(6):
        obj = [0.3 + 0.01 * i, -0.14 - 0.005 * i, 0.02]
        rows.append({"model": "follows", "task": "egg", "seed": i, "success": True, "phase": "placed",
                     "grasp": {"tcp": [obj[0] + 0.002, obj[1], 0.03], "object": obj, "err_xy_mm": 2.0}})
        rows.append({"model": "ignores", "task": "egg", "seed": i, "success": False, "phase": "touched",
                     "grasp": {"tcp": [0.3, -0.12 + 0.001 * rng.normal(), 0.03], "object": obj, "err_xy_mm": 30.0}})
    t = {r["model"]: r for r in ladder_table(rows) if r["task"] == "pooled"}
    assert t["follows"]["tracking"] == pytest.approx(1.0, abs=1e-6) and t["follows"]["grasp_err_mm"] == 2.0
    assert abs(t["ignores"]["tracking"]) < 0.2 and t["ignores"]["grasp_err_mm"] == 30.0


def test_the_ladder_plot_leaves_the_matplotlib_backend_alone(tmp_path):
    """Writing ladder.png must not switch the caller's backend (a notebook's inline backend)."""
    import matplotlib
    from hapticwam.eval.ladder import _plot
    before = matplotlib.get_backend()
    matplotlib.use("svg")                       # a backend other than the Agg the plot draws on
    try:
        row = {"model": "replay", "task": "pooled", "success_rate": 1.0, "ci_low": 0.9, "ci_high": 1.0}
        assert _plot([row], tmp_path / "l.png") == tmp_path / "l.png" and (tmp_path / "l.png").stat().st_size > 1000
        assert matplotlib.get_backend() == "svg"
    finally:
        matplotlib.use(before)


def test_split_rungs_train_with_and_without_the_hidden_forces(ladder):
    """The optional rungs ``bc_pose`` (rung 1 without the hidden forces) and ``bc_locator_forces``
    (rung 2 with them) train beside the ladder's own, reusing its locator."""
    from hapticwam.eval.ladder import SPLIT_RUNGS, prepare_rungs
    from hapticwam.checkpoint import read_checkpoint_config
    out, _ = ladder
    ckpts = prepare_rungs(DATA, out, BCTrainConfig(steps=5), progress=False, rungs=SPLIT_RUNGS,
                          locator_dir=out / "locator")
    assert set(ckpts) == set(SPLIT_RUNGS)
    pose = read_checkpoint_config(out / "bc_pose", "bc_state")["config"]["model"]
    forces = read_checkpoint_config(out / "bc_locator_forces", "bc_locator")["config"]["model"]
    assert pose["privileged"] and pose["hidden_forces"] is False
    assert not forces["privileged"] and forces["hidden_forces"] is True and forces["locator_frame"] == "start"
    rows = [{"model": m, "task": "carton", "success": True, "phase": "placed"} for m in SPLIT_RUNGS]
    assert {r["model"]: r["rung"] for r in ladder_table(rows) if r["task"] == "pooled"} == {"bc_pose": 1,
                                                                                           "bc_locator_forces": 2}


def test_cli_bc_rungs_train_the_profile_bc_section_with_set_overrides(monkeypatch, tmp_path):
    """``hapticwam ladder --set bc.steps=7`` trains the BC rungs for 7 updates (the profile's ``bc``
    section); ``--bc-steps`` replaces only the count."""
    import hapticwam.eval.ladder as lad
    seen = []
    monkeypatch.setattr(lad, "run_ladder", lambda *a, bc_train, **kw: seen.append(bc_train) or {"table": [],
                                                                                                  "report": "r"})
    from hapticwam.cli import main
    base = ["ladder", "--data", str(DATA), "--out", str(tmp_path), "--profile", "ci"]
    assert main(base + ["--set", "bc.steps=7", "--set", "bc.lr=0.002"]) == 0
    assert main(base + ["--set", "bc.lr=0.002", "--bc-steps", "9"]) == 0
    assert [(b.steps, b.lr) for b in seen] == [(7, 0.002), (9, 0.002)]


def test_touch_rungs_replan_at_contact_with_and_without_the_pinch_history(ladder):
    """``bc_locator_touch`` and its control ``bc_locator_cr``: rung 2 replanning when the gripper meets
    the object, one of them reading the pads' pinch history (BCConfig.touch_history)."""
    from hapticwam.eval.ladder import DAGGER_RUNGS, TOUCH_RUNGS, prepare_rungs
    from hapticwam.checkpoint import read_checkpoint_config
    out, _ = ladder
    ckpts = prepare_rungs(DATA, out, BCTrainConfig(steps=5), progress=False, rungs=TOUCH_RUNGS,
                          locator_dir=out / "locator")
    assert set(ckpts) == set(TOUCH_RUNGS) and set(TOUCH_RUNGS) <= set(DAGGER_RUNGS)
    touch, cr = (read_checkpoint_config(out / n, "bc_locator")["config"]["model"] for n in TOUCH_RUNGS)
    assert touch["touch_history"] and touch["contact_replan"] and touch["locator_frame"] == "start"
    assert not cr["touch_history"] and cr["contact_replan"] and not cr["privileged"]
    rows = [{"model": m, "task": "carton", "success": True, "phase": "placed"} for m in (*TOUCH_RUNGS, "bc_locator_touch_dag2")]
    assert {r["model"]: r["rung"] for r in ladder_table(rows) if r["task"] == "pooled"} == dict.fromkeys(
        (*TOUCH_RUNGS, "bc_locator_touch_dag2"), 2)


def test_the_replay_rung_replays_the_expert_of_the_rig_it_runs_on(tmp_path):
    """On ``sim.physics=touch`` rung 0 replays that rig's expert (its force targets follow the seed's
    touch physics) and places what it places; a replay written for another physics is rewritten by the
    ladder and refused by a bare evaluation."""
    from hapticwam.configs import get_profile
    from hapticwam.eval.protocol import evaluate
    from hapticwam.policy.replay import replay_sim, write_replay_checkpoint
    touch = get_profile("ci").override(["sim.physics=touch"])
    write_replay_checkpoint(tmp_path / "lad" / "replay")                   # a uniform one, as before
    res = run_ladder(DATA, tmp_path / "lad", tasks=["waffles"], seeds=[102, 103], rungs=("replay",),
                     episode_seconds=14.0, progress=False, config=touch)
    assert replay_sim(tmp_path / "lad" / "replay").physics == "touch"
    pooled = next(r for r in res["table"] if r["task"] == "pooled")
    assert pooled["placed"] == pooled["expert_placed"] == 2
    write_replay_checkpoint(tmp_path / "uniform")
    with pytest.raises(ValueError, match="a replay of the expert on sim.physics 'uniform', this evaluation runs 'touch'"):
        evaluate({"replay": tmp_path / "uniform"}, tmp_path / "ev", tasks=("waffles",), seeds={"waffles": [102]},
                 config=touch, progress=False)


def test_dagger_refits_rung_2_on_its_relabelled_rollouts_and_evaluates_it_beside(tmp_path):
    """``run_ladder(..., dagger_rounds=1)``: rung 2 rolls out on the dagger section's starts (one
    dataset per task, worker processes), is refitted on the demonstrations and those rollouts with
    their grip relabelled, and the refit is a rung-2 row of the table; a rerun resumes everything."""
    from hapticwam.checkpoint import read_checkpoint_config
    from hapticwam.configs import get_profile
    from hapticwam.data.manifest import read_manifest
    exp = get_profile("ci").replace("dagger", seeds_per_task=1, first_seed=6001)
    kw = dict(tasks=["carton"], seeds=[101], episode_seconds=3.0, bc_train=BCTrainConfig(steps=20),
              rungs=("bc_image",), progress=False, config=exp, dagger_rounds=1, workers=2)
    res = run_ladder(DATA, tmp_path, **kw)
    assert set(res["rungs"]) == {"bc_image", "bc_image_dag1"}
    rolls = tmp_path / "rollouts" / "bc_image_dag1" / "carton"
    eps = read_manifest(rolls)["episodes"]
    assert [e["name"] for e in eps] == ["carton_rollout_bc_image_06001"]
    run = read_checkpoint_config(tmp_path / "bc_image_dag1", "bc_image")["config"]
    assert run["relabel_grip"] is True and [r["dir"] for r in run["rollouts"]] == [str(rolls)]
    assert run["model"] == read_checkpoint_config(tmp_path / "bc_image", "bc_image")["config"]["model"]
    rounds = json.loads((tmp_path / "bc_image_dagger.json").read_text())["rounds"]
    assert rounds[0]["policy"] == "bc_image" and rounds[0]["seeds"] == "6001-6001"
    assert rounds[0]["rollout_samples"] == 30                      # 3 s at 10 Hz
    pooled = {r["model"]: r for r in res["table"] if r["task"] == "pooled"}
    assert pooled["bc_image_dag1"]["rung"] == 2 and pooled["bc_image_dag1"]["n"] == 1
    before = (rolls / "manifest.json").read_bytes()
    again = run_ladder(DATA, tmp_path, **kw)
    assert again["eval"]["ran"] == 0 and (rolls / "manifest.json").read_bytes() == before
    with pytest.raises(ValueError, match="dagger_rounds.*data_dir"):
        run_ladder(None, tmp_path, models={"bc_image": str(tmp_path / "bc_image")}, dagger_rounds=1, config=exp)


def test_a_dagger_refit_keeps_its_rung():
    from hapticwam.eval.ladder import rung_of
    assert rung_of("bc_locator_dag2")[0] == 2 and "DAgger on the grip (2 rounds)" in rung_of("bc_locator_dag2")[1]
    assert rung_of("bc_locator") == (2, "BC on proprioception + object locator (image)")
    assert rung_of("teacher")[0] == 4 and rung_of("mystery_dag1") == (None, "")


def test_the_yaw_rung_reads_a_yaw_locator_and_refuses_one_without(ladder, tmp_path):
    """``bc_locator_yaw``: rung 2 reading the locator's yaw estimate too (BCConfig.locator_yaw); without
    ``--locator`` the ladder trains a yaw locator of its own beside the plain one."""
    from hapticwam.eval.ladder import DAGGER_RUNGS, YAW_RUNGS, prepare_rungs
    from hapticwam.checkpoint import read_checkpoint_config
    out, _ = ladder
    with pytest.raises(ValueError, match=r"locator without yaw for rungs bc_locator_yaw"):
        prepare_rungs(DATA, tmp_path / "lad", BCTrainConfig(steps=5), progress=False, rungs=YAW_RUNGS,
                      locator_dir=out / "locator")
    assert not (tmp_path / "lad").exists()
    ckpts = prepare_rungs(DATA, tmp_path / "lad", BCTrainConfig(steps=5), progress=False,
                          rungs=("bc_locator", *YAW_RUNGS), locator_train=LOC)
    assert set(YAW_RUNGS) <= set(DAGGER_RUNGS) and set(ckpts) == {"bc_locator", *YAW_RUNGS}
    doc = read_checkpoint_config(tmp_path / "lad" / "bc_locator_yaw", "bc_locator")["config"]
    assert doc["model"]["locator_yaw"] and doc["locator"]["dir"].endswith("locator_yaw")
    assert read_checkpoint_config(tmp_path / "lad" / "locator_yaw", "locator")["config"]["model"]["yaw"]
    assert not read_checkpoint_config(tmp_path / "lad" / "locator", "locator")["config"]["model"]["yaw"]
    from hapticwam.policy.bc import load_bc_policy
    pol = load_bc_policy(tmp_path / "lad" / "bc_locator_yaw")
    assert pol.net.locator.cfg.yaw
    # two locators given (in either order): each rung reads the one of its kind; two of one kind are refused
    lad = tmp_path / "lad"
    both = prepare_rungs(DATA, tmp_path / "lad2", BCTrainConfig(steps=5), progress=False,
                         rungs=("bc_locator", *YAW_RUNGS), locator_dir=[lad / "locator_yaw", lad / "locator"])
    assert set(both) == {"bc_locator", *YAW_RUNGS} and not (tmp_path / "lad2" / "locator").exists()
    for name, loc in (("bc_locator", "locator"), ("bc_locator_yaw", "locator_yaw")):
        assert read_checkpoint_config(tmp_path / "lad2" / name, "bc_locator")["config"]["locator"]["dir"] == str(lad / loc)
    with pytest.raises(ValueError, match=r"both locators without yaw; give at most one of each"):
        prepare_rungs(DATA, tmp_path / "lad3", BCTrainConfig(steps=5), progress=False, rungs=YAW_RUNGS,
                      locator_dir=[lad / "locator", out / "locator"])
    assert not (tmp_path / "lad3").exists()
