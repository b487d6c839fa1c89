"""A 1-seed rollout of a tiny random student (ci profile, 3 s episode cap): a valid dataset whose
actions are the records' executed rows, records JSON, policy meta, resume, CLI entry point."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hapticwam.cli import main as cli_main
from hapticwam.configs import SimConfig
from hapticwam.data.episode import load_episode
from hapticwam.data.validate import validate_dataset
from hapticwam.data.windows import action_weight
from hapticwam.policy import rollout as rollout_mod
from hapticwam.configs import PolicyConfig
from hapticwam.checkpoint import save_checkpoint

SEED = 101
NAME = f"egg_rollout_student_{SEED:05d}"


@pytest.fixture(scope="module")
def ckpt(student, tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt") / "student"
    save_checkpoint(d, student, "student", student.checkpoint_config(), student.normalizers())
    return d


@pytest.fixture(scope="module")
def first(ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("rollout") / "data"
    res = rollout_mod.rollout(ckpt, "egg", [SEED], out, profile="ci", cfg=PolicyConfig(flow_steps=2, readout_flow_steps=2),
                              sim=SimConfig(episode_seconds=3.0), progress=False)
    return out, res


def test_rollout_writes_a_valid_dataset_with_records(first, ckpt):
    out, res = first
    assert validate_dataset(out) == []
    manifest = json.loads((out / "manifest.json").read_text())
    assert [e["name"] for e in manifest["episodes"]] == [NAME] and manifest["episodes"][0]["split"] == "train"
    assert manifest["profile"] == "ci" and manifest["config"]["policy"]["kind"] == "student"
    ep = load_episode(out / "episodes" / f"{NAME}.npz")
    assert ep.meta["source"] == "rollout" and ep.meta["kind"] == "nominal" and ep.meta["seed"] == SEED
    assert ep.meta["policy"]["kind"] == "student" and ep.meta["policy"]["ckpt"] == str(ckpt)
    assert ep.meta["policy"]["config"]["flow_steps"] == 2
    assert ep.meta["duration"] == pytest.approx(3.0)
    assert action_weight(ep.meta) == (1.0 if ep.meta["outcome"]["success"] else 0.0)

    doc = json.loads((out / "records" / f"{NAME}.json").read_text())
    assert doc["episode"] == NAME and doc["policy"]["kind"] == "student" and doc["outcome"] == ep.meta["outcome"]
    recs = doc["records"]
    assert recs[0]["first"] and not any(r["first"] for r in recs[1:])
    assert np.asarray(recs[0]["actions"]).shape == (4, 16, 7)
    # the executed actions are exactly the records' chunks, each played for its playback length
    played = np.concatenate([np.asarray(r["chunk"], np.float32)[:r["playback"]] for r in recs])
    acts = ep.arrays["action/value"]
    assert len(acts) == 30 and sum(r["playback"] for r in recs) >= 30
    np.testing.assert_array_equal(acts, played[:len(acts)])
    np.testing.assert_allclose([r["t"] for r in recs], np.cumsum([0] + [r["playback"] / 10 for r in recs[:-1]]),
                               atol=1e-6)

    row = res["episodes"][0]
    assert res["n"] == 1 and row["name"] == NAME and not row["skipped"] and row["replans"] == len(recs)
    assert row["success"] == ep.meta["outcome"]["success"]


def test_rollout_resumes_without_rewriting(first, ckpt):
    out, res = first
    before = (out / "episodes" / f"{NAME}.npz").stat().st_mtime_ns
    again = rollout_mod.rollout(ckpt, "egg", [SEED], out, profile="ci", cfg=PolicyConfig(flow_steps=2, readout_flow_steps=2),
                                sim=SimConfig(episode_seconds=3.0), progress=False)
    assert again["episodes"][0]["skipped"] and again["episodes"][0]["outcome"] == res["episodes"][0]["outcome"]
    assert again["episodes"][0]["replans"] == res["episodes"][0]["replans"]
    assert (out / "episodes" / f"{NAME}.npz").stat().st_mtime_ns == before
    assert validate_dataset(out) == []


def test_main_parses_seeds_and_refuses_bad_input(first, ckpt, capsys):
    out, _ = first
    assert cli_main(["rollout", "--policy", str(ckpt), "--task", "pancake", "--seeds", "1", "--out", str(out)]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert cli_main(["rollout", "--policy", str(ckpt), "--task", "egg", "--seeds", "a-b", "--out", str(out)]) == 2
    assert "--seeds 'a-b'" in capsys.readouterr().err
    # an already finished episode: main resumes it (no simulation) and reports the outcome
    assert cli_main(["rollout", "--policy", str(ckpt), "--task", "egg", "--seeds", str(SEED), "--out", str(out),
                             "--profile", "ci", "--flow-steps", "2", "--episode-seconds", "3", "--quiet"]) == 0
    assert "egg: " in capsys.readouterr().out


def test_a_ladder_rung_rolls_out_with_the_observations_it_reads(tmp_path):
    """Any policy kind rolls out (DAgger for the ladder's rungs): a privileged state rung gets the
    object pose it reads, and the recorded rows are the rung's own chunks."""
    from pathlib import Path
    from hapticwam.models.bc import BCConfig
    from hapticwam.train.bc import BCTrainConfig, train_bc
    data = Path(__file__).resolve().parents[2] / "data_samples" / "dataset"
    rung = tmp_path / "bc_state"
    train_bc(data, rung, BCTrainConfig(steps=3, batch_size=16), BCConfig(privileged=True), progress=False)
    res = rollout_mod.rollout(rung, "carton", [SEED], tmp_path / "rolls", profile="ci",
                              sim=SimConfig(episode_seconds=2.0), progress=False)
    name = f"carton_rollout_bc_state_{SEED:05d}"
    assert res["policy"]["kind"] == "bc_state" and res["episodes"][0]["name"] == name
    assert validate_dataset(tmp_path / "rolls") == []
    ep = load_episode(tmp_path / "rolls" / "episodes" / f"{name}.npz")
    recs = json.loads((tmp_path / "rolls" / "records" / f"{name}.json").read_text())["records"]
    n_exec = res["policy"]["config"]["n_execute"]
    played = np.concatenate([np.asarray(r["chunk"], np.float32)[:n_exec] for r in recs])
    acts = ep.arrays["action/value"]
    np.testing.assert_allclose(acts, played[:len(acts)], atol=1e-6)
