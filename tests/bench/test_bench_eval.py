"""``python -m hapticwam.bench eval --quick``: trials per minute at 1 and 2 workers from one run, the
trial files the same at both, every rate positive; bad --workers is a one-line error."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    p = subprocess.run([sys.executable, "-m", "hapticwam.bench", "eval", "--quick", "--out", str(d / "runs"),
                        "--json", str(d / "eval.json")], cwd=ROOT, env=ENV, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((d / "eval.json").read_text()), d


def test_keys_and_rates(result):
    r, d = result
    assert r["workers"] == [1, 2] and r["seeds"] == [101, 102] and r["episode_seconds"] == 3.0
    for arm in ("student", "dp"):
        assert set(r["trials_per_min"][arm]) == {"1", "2"} and min(r["trials_per_min"][arm].values()) > 0
        assert r["speedup"][arm] > 0 and r["eval_realtime_factor"][arm] > 0 and r["replan_ms_median"][arm] > 0
    assert r["identical_across_workers"] is True
    assert r["sim_realtime_factor"] > 0 and r["sim_realtime_factor_recorded"] > 0 and r["render_ms"] > 0
    assert set(r["meets_targets"]) == set(r["targets"])
    # every arm and count ran its own evaluation, with one trial file set per start
    for arm in ("student", "dp"):
        for w in (1, 2):
            assert len(list((d / "runs" / f"{arm}_w{w}" / "trials").glob("*.records.json"))) == 2


def test_bad_workers_is_a_one_line_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "hapticwam.bench", "eval", "--quick", "--workers", "2,4",
                        "--out", str(tmp_path)], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "--workers" in p.stderr and "starting with 1" in p.stderr
