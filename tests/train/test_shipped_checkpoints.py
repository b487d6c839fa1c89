"""The shipped teacher and student (data_samples/checkpoints, standard profile) load and their
reports say what the README and data_samples/README.md claim: both beat the majority-class
event baseline and the repeat-last-action baseline on their dataset's validation windows."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from hapticwam.models.wam import load_wam

CKPTS = Path(__file__).resolve().parents[2] / "data_samples" / "checkpoints"


@pytest.mark.parametrize("kind", ["teacher", "student"])
def test_shipped_checkpoint_loads_and_beats_both_baselines(kind):
    report = json.loads((CKPTS / kind / "report.json").read_text())
    assert report["kind"] == kind and report["profile"] == "standard"
    ev, act = report["event"], report["action"]
    assert ev["event_accuracy"] > ev["event_majority_accuracy"]
    assert ev["event_macro_f1"] > ev["event_majority_macro_f1"]
    assert act["action_mse_sampled"] < act["action_mse_repeat_last"]
    assert report["learning_works"] is True
    model = load_wam(CKPTS / kind, expected_kind=kind)
    assert model.student == (kind == "student")
    assert model.action_repr == "target" and not model.action_residual
    # the report was written for these weights: same parameter counts
    trainable, total = model.report_params()
    assert (trainable, total) == (report["params"]["trainable"], report["params"]["total"])
