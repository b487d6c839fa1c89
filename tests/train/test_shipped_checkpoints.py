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


def test_shipped_locator_finds_the_object_on_the_sample_dataset():
    """The shipped object locator (the one inside the shipped standard-profile WAMs' weights) puts
    its estimate within a few centimetres of the object on the sample dataset's episodes, far
    closer than the spread of the object positions it was never shown."""
    import numpy as np
    from hapticwam.models.locator import LocatorConfig
    from hapticwam.train.locator import load_locator, validate_locator
    from hapticwam.train.bc import load_samples
    loc = load_locator(CKPTS / "locator")
    assert loc.cfg == LocatorConfig()
    report = json.loads((CKPTS / "locator" / "report.json").read_text())
    assert report["val_err_mm_mean"] < 0.2 * report["val_label_spread_mm"]
    va = load_samples(CKPTS.parent / "dataset", "val", True)
    out = validate_locator(loc, va)
    assert out["val_err_mm_median"] < 0.3 * out["val_label_spread_mm"]
    assert np.isfinite(out["val_err_mm_before_grasp_mean"])
