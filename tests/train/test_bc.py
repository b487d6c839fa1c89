"""Behaviour cloning of the ladder's rungs (hapticwam.train.bc): DAgger on the grip."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticwam.checkpoint import CheckpointError, load_checkpoint
from hapticwam.data.episode import load_episode
from hapticwam.data.manifest import read_manifest
from hapticwam.data.synthetic import write_synthetic_dataset
from hapticwam.errors import WorkbenchError
from hapticwam.models.bc import BCConfig
from hapticwam.train.bc import BCTrainConfig, load_samples, train_bc
from hapticwam.train.relabel import grip_labels

from tests.train.conftest import GRID

TCFG = BCTrainConfig(steps=10, batch_size=32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("bc") / "data", tactile_grid=GRID)


def test_relabelled_samples_weigh_a_failed_rollout_by_its_grip_rows_alone(tmp_path, grip_rollouts):
    rolls = grip_rollouts(tmp_path / "rolls")
    plain = load_samples(rolls, "train", image=False)
    assert "weight" not in plain
    s = load_samples(rolls, "train", image=False, relabel=True)
    eps = [load_episode(rolls / e["file"]) for e in read_manifest(rolls)["episodes"]]
    n0, n1 = (len(ep.arrays["action/t"]) for ep in eps)
    assert len(plain["t"]) == n0 and len(s["t"]) == n0 + n1          # the crushed one joins only relabelled
    w = s["weight"]
    assert w.shape == s["actions"].shape == (n0 + n1, 16, 7)
    assert (w[:n0] == 1).all()                                        # placed: every element
    assert w[n0:, :, :6].sum() == 0 and w[n0:, :, 6].sum() > 0
    labels, relabelled = grip_labels(eps[1])
    assert relabelled.any()
    np.testing.assert_array_equal(s["actions"][n0:, 0], labels)       # each chunk's first row: the label
    assert not np.allclose(labels[relabelled, 6], eps[1].arrays["action/value"][relabelled, 6])
    # the inputs stay what the policy saw and issued
    np.testing.assert_array_equal(s["prev_action"][n0 + 1:, 6], eps[1].arrays["action/value"][:-1, 6])


def test_paced_samples_close_no_faster_and_weigh_what_the_pace_raised(tmp_path, grip_rollouts):
    rolls = grip_rollouts(tmp_path / "rolls")
    s = load_samples(rolls, "train", image=False, relabel=True)
    p = load_samples(rolls, "train", image=False, relabel=True, pace=True)
    assert p["actions"].shape == s["actions"].shape and p["weight"].shape == s["weight"].shape
    np.testing.assert_array_equal(p["actions"][..., :6], s["actions"][..., :6])
    np.testing.assert_array_equal(p["actions"][:, 0], s["actions"][:, 0])      # each chunk's first row
    assert (p["actions"][..., 6] >= s["actions"][..., 6] - 1e-7).all()
    raised = p["actions"][..., 6] > s["actions"][..., 6] + 1e-7
    assert raised.any() and (p["weight"][..., 6][raised] == 1).all()
    assert (p["weight"] >= s["weight"]).all()


def test_train_bc_with_relabelled_rollouts_reuses_refuses_and_names_bad_input(dataset, tmp_path, grip_rollouts):
    rolls = grip_rollouts(tmp_path / "rolls")
    mcfg = BCConfig(privileged=True, hidden_forces=False)
    base = train_bc(dataset, tmp_path / "base", TCFG, mcfg, progress=False)
    out = tmp_path / "dag"
    rep = train_bc(dataset, out, TCFG, mcfg, progress=False, rollouts=[rolls], relabel_grip=True)
    n_roll = sum(len(load_episode(rolls / e["file"]).arrays["action/t"]) for e in read_manifest(rolls)["episodes"])
    assert base["rollout_samples"] == 0 and rep["rollout_samples"] == n_roll
    assert rep["train_samples"] == base["train_samples"] + n_roll
    assert rep["val_samples"] == base["val_samples"]                  # validation: the demonstrations'
    assert train_bc(dataset, out, TCFG, mcfg, progress=False, rollouts=[rolls], relabel_grip=True) == rep
    with pytest.raises(CheckpointError, match="another config or dataset"):
        train_bc(dataset, out, TCFG, mcfg, progress=False, rollouts=[rolls])           # not relabelled
    with pytest.raises(CheckpointError, match="another config or dataset"):
        train_bc(dataset, out, TCFG, mcfg, progress=False)                             # no rollouts
    with pytest.raises(CheckpointError, match="another config or dataset"):        # paced: another run
        train_bc(dataset, out, BCTrainConfig(steps=10, batch_size=32, relabel_pace=True), mcfg, progress=False,
                 rollouts=[rolls], relabel_grip=True)
    with pytest.raises(ValueError, match="relabel_grip.*rollouts"):
        train_bc(dataset, tmp_path / "x", TCFG, mcfg, progress=False, relabel_grip=True)
    with pytest.raises(WorkbenchError, match=r"nowhere/manifest.json: not found"):
        train_bc(dataset, tmp_path / "y", TCFG, mcfg, progress=False, rollouts=[tmp_path / "nowhere"])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_rollouts_of_a_rung_cloned_from_a_fixed_grip_demonstrator_are_relabelled_by_its_rule(
        dataset, tmp_path, grip_rollouts, monkeypatch):
    """CollectConfig.fixed_squeeze_mm on the demonstrations: DAgger relabels the rollouts' grips to the
    demonstrator's one aperture (the grip width less the squeeze), not to the force-aware expert's."""
    import json
    import shutil
    from hapticwam.data.tasks import get_task
    from hapticwam.train import bc as bc_mod
    rolls = grip_rollouts(tmp_path / "rolls")
    task = read_manifest(rolls)["episodes"][1]["task"]
    s = load_samples(rolls, "train", image=False, relabel=True, squeeze={task: 0.004})
    force = load_samples(rolls, "train", image=False, relabel=True)
    grip = s["weight"][..., 6] > 0
    n0 = len(load_episode(rolls / read_manifest(rolls)["episodes"][0]["file"]).arrays["action/t"])
    rel = grip_labels(load_episode(rolls / read_manifest(rolls)["episodes"][1]["file"]))[1]
    np.testing.assert_allclose(s["actions"][n0:, 0, 6][rel], get_task(task).grip_width - 0.004, atol=1e-6)
    assert not np.allclose(s["actions"][n0:, 0, 6][rel], force["actions"][n0:, 0, 6][rel])
    assert grip.any()
    fixed = tmp_path / "fixed_demos"
    shutil.copytree(dataset, fixed)
    m = json.loads((fixed / "manifest.json").read_text())
    m["config"].setdefault("collect", {})["fixed_squeeze_mm"] = {task: 4.0}
    (fixed / "manifest.json").write_text(json.dumps(m))
    seen = []
    real = bc_mod.load_samples
    monkeypatch.setattr(bc_mod, "load_samples", lambda *a, **k: seen.append(k.get("squeeze")) or real(*a, **k))
    train_bc(fixed, tmp_path / "dag", TCFG, BCConfig(privileged=True, hidden_forces=False), progress=False,
             rollouts=[rolls], relabel_grip=True)
    assert seen[-1] == {task: pytest.approx(0.004)}
    train_bc(dataset, tmp_path / "dag_force", TCFG, BCConfig(privileged=True, hidden_forces=False), progress=False,
             rollouts=[rolls], relabel_grip=True)
    assert seen[-1] == {}


def test_same_seed_same_rung_with_rollouts(dataset, tmp_path, grip_rollouts):
    rolls = grip_rollouts(tmp_path / "rolls")
    mcfg = BCConfig(privileged=True, hidden_forces=False)
    reps = [train_bc(dataset, tmp_path / f"r{i}", TCFG, mcfg, progress=False, rollouts=[rolls], relabel_grip=True)
            for i in range(2)]
    states = [load_checkpoint(tmp_path / f"r{i}", "bc_state")[0] for i in range(2)]
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    assert reps[0]["train_loss_last"] == reps[1]["train_loss_last"]


def test_a_touch_history_rung_trains_on_each_episodes_pinch_and_an_older_run_is_still_reused(dataset, tmp_path):
    """BCConfig.touch_history: the samples carry each episode's pinch features (computed tick by tick
    from its own start), the rung's features end with them; a run recorded before a BC setting existed
    (its config lacks the field) is reused when the setting is at its default, not refused."""
    import json
    from hapticwam.models.bc import feature_layout, pinch_history
    from hapticwam.data.ticks import tick_samples
    assert "pinch_history" not in load_samples(dataset, "train", image=False)      # only when a rung reads it
    s = load_samples(dataset, "train", image=False, pinch=True)
    eps = [load_episode(dataset / e["file"]) for e in read_manifest(dataset)["episodes"]
           if e["split"] == "train" and e["kind"] == "nominal" and e["outcome"]["success"]]
    per = [pinch_history(*(lambda t: (t["robot_state"], t["contact_state"]))(tick_samples(ep, with_rgb=False)))
           for ep in eps]
    np.testing.assert_array_equal(s["pinch_history"], np.concatenate(per))
    assert s["pinch_history"][:, 0].any()
    out = tmp_path / "touch"
    rep = train_bc(dataset, out, TCFG, BCConfig(privileged=True, hidden_forces=False, touch_history=True), progress=False)
    state, config, norms, _ = load_checkpoint(out, "bc_state")
    n_f = sum(w for _, w, _ in feature_layout(True, False, touch_history=True))
    assert len(norms["bc"]["feat_mean"]) == n_f and config["model"]["touch_history"] is True
    assert np.isfinite(rep["val_pos_err_mm"])
    plain = tmp_path / "plain"
    first = train_bc(dataset, plain, TCFG, BCConfig(privileged=True, hidden_forces=False), progress=False)
    doc = json.loads((plain / "config.json").read_text())
    del doc["config"]["model"]["touch_history"]                      # as written before the field existed
    (plain / "config.json").write_text(json.dumps(doc))
    assert train_bc(dataset, plain, TCFG, BCConfig(privileged=True, hidden_forces=False), progress=False) == first
    with pytest.raises(CheckpointError, match="another config"):
        train_bc(dataset, plain, TCFG, BCConfig(privileged=True, hidden_forces=False, touch_history=True), progress=False)
