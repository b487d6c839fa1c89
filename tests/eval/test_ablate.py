"""The contact-imagination ablation with a tiny random student: the offline terminal-endpoint-error
probe on the shipped dataset's validation episodes (first close, anchors, no-move reference by hand,
endpoint = TCP + summed dpos of the deployed chunk) and the closed-loop conditions on one start."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from hapticwam.cli import main as cli_main
from hapticwam.configs import get_profile
from hapticwam.data.episode import Episode, load_episode
from hapticwam.data.manifest import episode_paths
from hapticwam.eval.ablate import (SAMPLE_DATASET, ablate, anchor_seed, first_close_time, probe_anchors,
                                   probe_observation)
from hapticwam.policy.replan import load_policy

CONDS = {"intact", "zero_contact", "zero_acc", "no_move"}


@pytest.fixture(scope="module")
def ablation(student_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation") / "abl"
    return out, ablate(student_dir, out, data_dir=SAMPLE_DATASET, profile="ci", tasks=("egg",), starts=1,
                       progress=False)


def _actions_episode(aperture_mm) -> Episode:
    ap = np.asarray(aperture_mm, np.float32) / 1000
    vals = np.zeros((len(ap), 7), np.float32)
    vals[:, 6] = ap
    return Episode({"action/t": np.arange(len(ap)) / 10.0, "action/value": vals}, {"task": "egg"})


def test_first_close_and_anchors():
    # pre-grasp adjustment (0.5 mm / row, 5 mm in total) is no close; the 4 mm step at row 12 is
    ep = _actions_episode([80, 80, 79.5, 79, 78.5, 78, 77.5, 77, 76.5, 76, 75.5, 75, 71, 67, 67])
    assert first_close_time(ep) == pytest.approx(1.2)
    assert first_close_time(_actions_episode([80] * 10 + [78, 76])) is None
    a = probe_anchors(3.7)
    np.testing.assert_allclose(a, 3.7 - 0.1 * np.arange(15, 0, -1), atol=1e-9)
    assert len(a) == 15 and a[-1] < 3.7
    np.testing.assert_allclose(probe_anchors(1.2), [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1],
                               atol=1e-9)


def test_probe_json_has_the_conditions_and_no_move_reference(ablation):
    out, res = ablation
    probe = json.loads((out / "probe.json").read_text())
    assert set(probe) == CONDS and all(math.isfinite(v) and v > 0 for v in probe.values())
    pr = res["probe"]
    val = episode_paths(SAMPLE_DATASET, split="val")
    assert pr["n_episodes"] + len(pr["skipped"]) == min(len(val), get_profile("ci").eval.probe_episodes)
    assert pr["n_anchors"] == sum(len(e["anchors"]) for e in pr["episodes"]) > 0
    details = json.loads((out / "probe_details.json").read_text())
    assert details["means"] == pytest.approx(probe)
    pooled = [x for e in details["episodes"] for x in e["no_move_mm"]]
    assert probe["no_move"] == pytest.approx(float(np.mean(pooled)))


def test_no_move_reference_by_hand(ablation):
    out, res = ablation
    e = res["probe"]["episodes"][0]
    ep = load_episode(e["path"])
    a = ep.arrays
    ap = a["action/value"][:, 6]
    i = next(k for k in range(1, len(ap)) if ap[k] < ap[k - 1] - 0.003)
    t_close = a["action/t"][i]
    assert e["t_close"] == pytest.approx(t_close)
    by_hand = []
    for k in range(15, 0, -1):
        t = t_close - 0.1 * k
        if t < 0:
            continue
        now = a["robot/ee_pos"][np.searchsorted(a["robot/t"], t + 1e-9) - 1]
        fut = a["robot/ee_pos"][min(np.searchsorted(a["robot/t"], t + 1.6 + 1e-9) - 1, len(a["robot/t"]) - 1)]
        by_hand.append(1000 * np.linalg.norm(fut.astype(np.float64) - now))
    np.testing.assert_allclose(e["no_move_mm"], by_hand, rtol=1e-6)
    assert e["means"]["no_move"] == pytest.approx(np.mean(by_hand))


def test_endpoint_error_is_the_deployed_chunk_endpoint(ablation, student_dir):
    """Re-sample one anchor as the probe does: TCP + summed dpos of predict_action_chunk vs TCP 1.6 s later."""
    out, res = ablation
    e = res["probe"]["episodes"][0]
    ep = load_episode(e["path"])
    pol = load_policy(student_dir, get_profile("ci").policy.replace(zero_contact=True))
    k = 3
    obs = probe_observation(ep, e["anchors"][k], get_profile("ci").window)
    np.testing.assert_allclose(obs["robot_state"][:3], e["tcp_now"][k], atol=1e-6)
    pol.reset(seed=anchor_seed(pol.cfg.seed, e["index"], k))
    chunk = pol.predict_action_chunk(obs)
    end = np.asarray(e["tcp_now"][k]) + chunk[:, :3].astype(np.float64).sum(0)
    err = 1000 * np.linalg.norm(end - np.asarray(e["tcp_future"][k]))
    assert e["errors_mm"]["zero_contact"][k] == pytest.approx(err, rel=1e-5)
    assert pol.records[-1].first                     # an independent replan, as at a deployment's first


def test_closed_loop_conditions_and_report(ablation, student_dir, capsys):
    out, res = ablation
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["condition"] for r in rows) == ["intact", "zero_acc", "zero_contact"]
    assert {(r["model"], r["task"], r["seed"]) for r in rows} == {("student", "egg", "101")}
    assert sorted(int(r["order"]) for r in rows) == [0, 1, 2]
    cfgs = {r["condition"]: json.loads((out / "trials" / f"student__{r['condition']}__egg__101.records.json")
                                       .read_text())["policy"]["config"] for r in rows}
    assert cfgs["zero_contact"]["zero_contact"] and not cfgs["zero_contact"]["zero_acc"]
    assert cfgs["zero_acc"]["zero_acc"] and not cfgs["intact"]["zero_contact"] and not cfgs["intact"]["zero_acc"]
    md = (out / "report.md").read_text()
    assert "endpoint-error probe" in md and "Zero contact" in md and "No move" in md
    assert {r["condition"] for r in res["report"]["ablation"]} == {"intact", "zero_contact", "zero_acc"}
    # the CLI resumes: no trial re-runs, the probe is recomputed identically
    before = json.loads((out / "probe.json").read_text())
    assert cli_main(["ablate", "--student", str(student_dir), "--out", str(out), "--data", str(SAMPLE_DATASET), "--profile", "ci",
                 "--tasks", "egg", "--starts", "1", "--quiet"]) == 0
    assert "endpoint error" in capsys.readouterr().out
    assert json.loads((out / "probe.json").read_text()) == pytest.approx(before)
