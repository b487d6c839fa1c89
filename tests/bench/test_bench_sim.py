"""``python -m hapticwam.bench sim --quick``: the simulator benchmark writes every key, all positive."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import pytest

from hapticwam.bench.__main__ import build_parser

ROOT = Path(__file__).resolve().parents[2]
RATES = ("physics_only_steps_per_s", "tactile_native_steps_per_s", "tactile_steps_per_s",
         "tactile_8hz_steps_per_s", "tactile_full_steps_per_s")
POSITIVE = RATES + ("render_ms", "realtime_factor", "realtime_factor_full", "eval_realtime_factor", "tactile_cost_ratio",
                    "tactile_8hz_cost_ratio", "tactile_full_cost_ratio", "tactile_eval_ms",
                    "tactile_full_eval_ms", "steps_per_episode", "threads", "cpu_share")


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "sim.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}
    p = subprocess.run([sys.executable, "-m", "hapticwam.bench", "sim", "--quick", "--json", str(out)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(out.read_text())
    assert json.loads(p.stdout) == r                   # printed and written alike
    return r


def test_bench_sim_reports_every_key_positive(result):
    for k in POSITIVE:
        assert k in result, k
        assert result[k] > 0, (k, result[k])
    cpu = result["cpu_time_based"]
    for k in POSITIVE:
        if k in cpu:
            assert cpu[k] > 0, ("cpu_time_based", k)
    assert result["mujoco_version"] == mujoco.__version__
    assert result["threads"] == 1 and result["quick"] is True


def test_bench_sim_numbers_are_consistent(result):
    r = result
    # ratios are the quotients they claim to be
    assert r["tactile_cost_ratio"] == pytest.approx(r["physics_only_steps_per_s"] / r["tactile_steps_per_s"], rel=1e-2)
    assert r["tactile_8hz_cost_ratio"] == pytest.approx(
        r["physics_only_steps_per_s"] / r["tactile_8hz_steps_per_s"], rel=1e-2)
    # evaluating on every step costs more than stepping alone, and the full grid more than 48 x 36
    # (CPU time: immune to other jobs on a shared machine)
    cpu = r["cpu_time_based"]
    assert cpu["tactile_steps_per_s"] < cpu["physics_only_steps_per_s"]
    assert cpu["tactile_full_steps_per_s"] < cpu["tactile_steps_per_s"]
    assert cpu["tactile_full_eval_ms"] > cpu["tactile_eval_ms"]
    # the quick episode is truncated to 20 actions at 10 Hz: 2 s + the 3 settle steps
    assert r["steps_per_episode"] == 2300 and r["episode_sim_s"] == pytest.approx(2.3)
    assert r["realtime_factor"] == pytest.approx(r["episode_sim_s"] / r["episode_wall_s"], rel=2e-2)
    # the timed state is a grasp: both pads squeeze the object
    g = r["grasp_state"]
    assert g["ncon"] >= 2 and min(g["pad_forces_n"]) > 1.0
    assert set(r["meets_targets"]) == set(r["targets"]) == {"realtime_factor", "realtime_factor_full",
                                                             "tactile_8hz_cost_ratio", "eval_realtime_factor"}


def test_dispatcher_lists_sim():
    args = build_parser().parse_args(["sim", "--quick", "--json", "x.json"])
    assert args.command == "sim" and args.quick and args.json == "x.json" and args.task == "waffles"
    assert build_parser().parse_args(["sim"]).quick is False
