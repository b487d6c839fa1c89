"""The task registry: one TaskSpec per task; a fourth task is one entry plus its scene asset."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from hapticwam.data import schema
from hapticwam.data import tasks as reg

ROOT = Path(__file__).resolve().parents[2]
SHIPPED_LOCATOR = ROOT / "data_samples" / "checkpoints" / "locator"



def test_the_registry_is_schema_s_task_list_in_order():
    assert schema.TASKS == reg.task_names() == reg.ORIGINAL_TASKS
    assert schema.TASK_TEXT == {t: reg.get_task(t).text for t in schema.TASKS}
    assert [reg.get_task(t).seed_key for t in schema.TASKS] == [0, 1, 2]      # the draws' seeds, fixed
    assert reg.force_reference_tasks() == ("waffles", "carton")
    assert [t for t in schema.TASKS if reg.get_task(t).damage == "crack"] == ["egg"]
    assert reg.eval_seeds("paper")["egg"] == tuple(range(101, 111))
    with pytest.raises(ValueError, match=r"unknown task 'plate'; expected one of \('waffles', 'carton', 'egg'\)"):
        reg.get_task("plate")


def test_bad_specs_and_clashes_are_refused(block_task):
    with pytest.raises(ValueError, match="hidden_ranges"):
        dataclasses.replace(block_task, hidden_ranges={"mass": (0.1, 0.2)})
    with pytest.raises(ValueError, match="damage"):
        dataclasses.replace(block_task, damage="melt")
    with pytest.raises(ValueError, match="already registered"):
        reg.register_task(reg.get_task("egg"))
    with pytest.raises(ValueError, match="seed_key 2 is already task 'egg'"):
        reg.register_task(dataclasses.replace(block_task, seed_key=2))
    assert schema.TASKS == reg.ORIGINAL_TASKS
    with pytest.raises(ValueError, match=r"TouchRanges.grip: expected \(lo, hi\) with 0 < lo <= hi"):
        reg.TouchRanges(grip=(5.0, 1.0), friction=(0.2, 0.5), softness=(0.004, 0.02), crush_ratio=(1.9, 2.3))
    with pytest.raises(ValueError, match="TouchRanges.crush_ratio: expected lo > 1"):
        reg.TouchRanges(grip=(1.0, 5.0), friction=(0.2, 0.5), softness=(0.004, 0.02), crush_ratio=(0.8, 2.3))
    with pytest.raises(ValueError, match=r"TaskSpec\('block'\).touch: expected a TouchRanges"):
        dataclasses.replace(block_task, touch={"grip": (1, 2)})
    assert all(reg.get_task(t).touch is not None for t in reg.ORIGINAL_TASKS)


def test_a_registered_task_runs_collect_validate_evaluate(tmp_path, block_task):
    """One entry: the block is collected, validates, and the replayed expert places it closed loop;
    the shipped checkpoints keep their three-task width and name the block when asked for it."""
    from hapticwam.configs import get_profile
    from hapticwam.data.synthetic import synthetic_episode
    from hapticwam.data.episode import validate_episode
    from hapticwam.data.validate import validate_dataset
    from hapticwam.eval.protocol import evaluate
    from hapticwam.policy.replay import write_replay_checkpoint
    from hapticwam.sim.collect import collect

    with reg.registered(block_task):
        assert schema.TASKS[-1] == "block" and schema.TASK_TEXT["block"] == block_task.text
        a, m = synthetic_episode("block", 0, duration=3.0)                      # derived synthetic object
        validate_episode(a, m)

        cfg = get_profile("ci")
        man = collect(tmp_path / "ds", ["block"], 1, 0, cfg=cfg, progress=False)
        assert [(e["task"], e["kind"]) for e in man["episodes"]] == [("block", "nominal")]
        assert man["episodes"][0]["outcome"]["success"], man["episodes"][0]["outcome"]
        assert validate_dataset(tmp_path / "ds") == []

        ckpt = write_replay_checkpoint(tmp_path / "replay", cfg.sim)
        ev = dataclasses.replace(cfg.eval, episode_seconds=cfg.sim.episode_seconds)   # the whole pick-and-place
        res = evaluate({"replay": ckpt}, tmp_path / "ev", tasks=["block"], seeds={"block": block_task.seeds("ci")},
                       profile="ci", cfg=ev, progress=False)
        (row,) = res["rows"]
        assert (row["task"], int(row["seed"])) == ("block", 101)
        trial = json.loads(next((tmp_path / "ev" / "trials").glob("replay__*__block__101.json")).read_text())
        assert trial["task"] == "block" and trial["phase"] == "placed" and row["success"] in (True, "True", 1)

        # a checkpoint without a task list means the three original tasks: its width does not change
        if SHIPPED_LOCATOR.is_dir():
            from hapticwam.train.locator import load_locator
            loc = load_locator(SHIPPED_LOCATOR)
            assert loc.tasks == reg.ORIGINAL_TASKS and loc.head[0].in_features == 3 * loc.cfg.keypoints + 3
        from hapticwam.models.locator import ObjectLocator
        assert ObjectLocator().tasks == (*reg.ORIGINAL_TASKS, "block")          # a new model: every task
        with pytest.raises(ValueError, match=r"task 'block' is not one of the tasks it was trained with \('waffles', "):
            reg.task_index(reg.checkpoint_tasks({}), "block", "locator")
    assert "block" not in schema.TASKS and reg.task_names() == reg.ORIGINAL_TASKS
    assert np.isfinite(a["robot/q"]).all()
