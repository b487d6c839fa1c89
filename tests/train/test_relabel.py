import numpy as np
import pytest

from hapticwam.data.episode import Episode
from hapticwam.data.synthetic import synthetic_episode
from hapticwam.data.ticks import action_chunks
from hapticwam.sim.expert import nominal_force_target
from hapticwam.sim.scene import GRIPPER_KP
from hapticwam.data.tasks import get_task
from hapticwam.train.relabel import (FREE_STEP_M, NEAR_M, NEAR_STEP_M, PINCH_STEP_M, demonstrator_squeeze, grip_labels,
                                     pace_chunks, paced_chunks, relabelled_rows)


def _grip_episode(crush_n=10.0, min_grip_n=2.0):
    """A synthetic episode whose grip is set by hand: the pads press from 3 s to 6 s at a
    measured 45 mm, the command squeezes to 30 mm until 5.5 s, then opens to 70 mm."""
    a, m = synthetic_episode("carton", 0, "nominal", tactile_grid=(12, 9))
    ta, tr, tt = a["action/t"], a["robot/t"], a["tactile/t"]
    ap = np.where(ta < 3.0, 0.060, np.where(ta < 5.5, 0.030, 0.070))
    a["action/value"][:, 6] = ap
    a["robot/gripper"][:, 0] = np.where(tr < 3.0, 0.060, 0.045)
    fz = np.where((tt >= 3.0) & (tt < 6.0), 15.0, 0.0)
    a["tactile/state"][:, :, 2] = fz[:, None]
    m["hidden"] = {"min_grip_n": min_grip_n, "crush_n": crush_n}
    return Episode(a, m)


def test_grip_rows_get_the_command_that_holds_the_experts_force():
    ep = _grip_episode()
    value, relabelled = grip_labels(ep)
    t = ep.arrays["action/t"]
    f = nominal_force_target(2.0, 10.0)
    assert f == pytest.approx(1.6 * 2.0 + 0.35)
    # every squeezing row while both pads press (a tactile tick at or after 3 s) is relabelled ...
    press = (t >= 3.0) & (t < 5.5)
    assert relabelled[press].all() and not relabelled[t < 3.0].any()
    assert np.allclose(value[relabelled, 6], 0.045 - f / GRIPPER_KP)
    # ... at a pinch of f: GRIPPER_KP * (measured - commanded)
    assert np.allclose(GRIPPER_KP * (0.045 - value[relabelled, 6]), f, atol=1e-3)
    # the release (a command above the measured aperture) and the arm rows stay as issued
    assert not relabelled[t >= 5.5].any()
    assert np.array_equal(value[~relabelled], ep.arrays["action/value"][~relabelled])
    assert np.array_equal(value[:, :6], ep.arrays["action/value"][:, :6])


def test_the_force_target_is_capped_below_the_crush_force():
    ep = _grip_episode(crush_n=4.0, min_grip_n=3.0)
    value, relabelled = grip_labels(ep)
    assert np.allclose(GRIPPER_KP * (0.045 - value[relabelled, 6]), 0.7 * 4.0, atol=1e-3)


def test_an_episode_without_the_hidden_forces_is_refused_by_name():
    a, m = synthetic_episode("carton", 0, "nominal", tactile_grid=(12, 9))
    with pytest.raises(ValueError, match="meta.hidden must hold min_grip_n and crush_n"):
        grip_labels(Episode(a, m))
    del a["tactile/state"]
    m["hidden"] = {"min_grip_n": 1.0, "crush_n": 5.0}
    with pytest.raises(ValueError, match="tactile/state"):
        grip_labels(Episode(a, m))


def test_a_fixed_grip_demonstrator_relabels_every_grip_row_to_its_one_aperture():
    """CollectConfig.fixed_squeeze_mm: the rule is the grip width less the squeeze, whatever the
    hidden physics (none needed); the same rows as the force rule's are relabelled."""
    ep = _grip_episode(crush_n=4.0, min_grip_n=3.0)
    force, rows_force = grip_labels(ep)
    del ep.meta["hidden"]
    value, relabelled = grip_labels(ep, fixed_squeeze_m=0.007)
    assert np.array_equal(relabelled, rows_force) and relabelled.sum() > 5
    assert np.allclose(value[relabelled, 6], get_task("carton").grip_width - 0.007)
    assert not np.allclose(value[relabelled, 6], force[relabelled, 6])
    assert np.array_equal(value[~relabelled], ep.arrays["action/value"][~relabelled])
    # relabelled_rows takes the rule per task; another task's squeeze leaves the force rule (and its need)
    ep.meta["outcome"] = {"success": False}
    labels, w = relabelled_rows(ep, {"carton": 0.007})
    assert np.array_equal(labels, value) and w[relabelled, 6].all() and not w[:, :6].any()
    with pytest.raises(ValueError, match="meta.hidden"):
        relabelled_rows(ep, {"egg": 0.003})
    assert demonstrator_squeeze({"config": {"collect": {"fixed_squeeze_mm": {"egg": 3, "carton": 7.5}}}}) == {
        "egg": pytest.approx(0.003), "carton": pytest.approx(0.0075)}
    assert demonstrator_squeeze({"config": {"collect": {"nominal": 4}}}) == {} == demonstrator_squeeze({})


def test_a_chunk_never_closes_faster_than_the_expert_and_keeps_its_openings():
    w = 0.040
    # one chunk slams from 70 mm to 30 mm in a row and holds; one opens from 30 mm to 70 mm
    slam = np.r_[0.070, np.full(15, 0.030)]
    opening = np.r_[0.030, np.full(15, 0.070)]
    paced, changed = pace_chunks(np.stack([slam, opening]), w)
    assert paced.shape == (2, 16) and paced[0, 0] == pytest.approx(0.070)
    steps = -np.diff(paced[0].astype(np.float64))
    far, near, pinch = paced[0, :-1] > w + NEAR_M, (paced[0, :-1] > w) & (paced[0, :-1] <= w + NEAR_M), paced[0, :-1] <= w
    assert (steps[far] <= FREE_STEP_M + 1e-7).all() and (steps[near] <= NEAR_STEP_M + 1e-7).all()
    assert (steps[pinch] <= PINCH_STEP_M + 1e-7).all() and near.sum() >= 3
    assert (paced[0] >= slam - 1e-7).all() and changed[0, 1:].all() and not changed[0, 0]
    assert np.allclose(paced[1], opening) and not changed[1].any()      # an opening stays as issued
    with pytest.raises(ValueError, match="width"):
        pace_chunks(np.stack([slam]), 0.0)
    with pytest.raises(ValueError, match="chunks"):
        pace_chunks(slam, w)


def test_paced_chunks_weigh_the_raised_apertures_of_a_failed_rollout():
    ep = _grip_episode()
    ep.meta["outcome"] = {"success": False}
    labels, row_weight = relabelled_rows(ep)
    T = len(labels)
    chunks, weight = paced_chunks(ep, action_chunks(labels, 16),
                                  row_weight[np.minimum(np.arange(T)[:, None] + np.arange(16)[None], T - 1)])
    t = ep.arrays["action/t"]
    k = int(np.argmax(t >= 3.0)) - 1                      # the chunk that starts just before the pinch
    assert chunks[k, 1, 6] > labels[k + 1, 6]              # the 30 mm jump is paced ...
    assert weight[k, 1, 6] == 1.0 and not weight[k, :, :6].any()   # ... and carries the loss
    assert np.array_equal(chunks[..., :6], action_chunks(labels, 16)[..., :6])   # the arm rows as relabelled
