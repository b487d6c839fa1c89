"""The replan loop: one batched sample per replan, previous-package hand-over, screening,
continuity, closing veto, uncertainty-dependent playback, ablation pass-through, JSON records,
student blindness to tactile keys, config validation."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from hapticwam.configs import PolicyConfig
from hapticwam.policy.replan import HapticWAMPolicy, ReplanRecord

K = 4
AP0 = 0.08          # current commanded aperture of the fabricated observations (m)


class SampleSpy:
    """Wraps ``model.sample``: counts calls, keeps their kwargs and outputs; ``edit(out)`` may
    replace fields of the output (fabricated candidates)."""

    def __init__(self, model, monkeypatch, edit=None):
        self.calls, self.outputs, self._orig, self.edit = [], [], model.sample, edit
        monkeypatch.setattr(model, "sample", self)

    def __call__(self, batch, **kw):
        self.calls.append({"batch": batch, **kw})
        out = self._orig(batch, **kw)
        if self.edit is not None:
            out = self.edit(out)
        self.outputs.append(out)
        return out


def obs_at(env_obs, aperture=AP0, z=0.10, **extra):
    o = dict(env_obs)
    o["prev_action"] = np.array([0, 0, 0, 0, 0, 0, aperture], np.float32)
    rs = np.array(o["robot_state"], np.float32)
    rs[2] = z
    o["robot_state"] = rs
    o.update(extra)
    return o


def chunks(aperture_end=AP0, dz=0.0, n=K):
    """(1, n, 16, 7) candidates: constant dz per row, aperture ramping from AP0 to aperture_end."""
    a = torch.zeros(1, n, 16, 7)
    a[..., 2] = dz
    a[..., 6] = torch.linspace(AP0, aperture_end, 16)
    return a


def fabricate(actions=None, p_none=None, log_sigma=None, gate=None):
    def edit(out):
        changes = {}
        if actions is not None:
            changes["actions"] = actions.clone()
        if p_none is not None:
            ep = torch.zeros_like(out.event_probs)
            pn = torch.as_tensor(p_none, dtype=ep.dtype).reshape(1, -1, 1).expand(1, ep.shape[1], 3)
            ep[..., 0] = pn
            ep[..., 1] = 1.0 - pn                                   # the rest on "onset"
            changes["event_probs"] = ep
        if log_sigma is not None:
            changes["log_sigma"] = torch.full_like(out.log_sigma, float(log_sigma))
        if gate is not None:
            changes["gate"] = torch.full_like(out.gate, float(gate))
        return dataclasses.replace(out, **changes)
    return edit


@pytest.mark.parametrize("which", ["teacher", "student"])
def test_chunk_shapes_and_one_batched_sample(which, teacher, student, env_obs, monkeypatch):
    model = {"teacher": teacher, "student": student}[which]
    spy = SampleSpy(model, monkeypatch)
    policy = HapticWAMPolicy(model, PolicyConfig(n_candidates=K, flow_steps=3))
    assert policy.kind == which
    chunk = policy.predict_action_chunk(env_obs)
    assert chunk.shape == (16, 7) and chunk.dtype == np.float32 and np.isfinite(chunk).all()
    assert len(spy.calls) == 1                                        # K candidates, one batched call
    assert spy.calls[0]["n_candidates"] == K and spy.calls[0]["n_steps"] == 3
    assert spy.outputs[0].actions.shape == (1, K, 16, 7)
    assert spy.calls[0]["batch"]["prev_chunk"].shape == (1, 16, 7)
    rec = policy.records[0]
    assert rec.actions.shape == (K, 16, 7) and rec.polylines.shape == (K, 16, 3)
    assert rec.event_probs.shape == (K, 3, 5) and rec.p_evt.shape == (5,)
    for name in ("scores", "continuity", "penalty_contact", "penalty_descent", "p_contact", "log_sigma_mean",
                 "rejected", "vetoed"):
        assert getattr(rec, name).shape == (K,), name
    np.testing.assert_allclose(rec.polylines, env_obs["robot_state"][:3] + np.cumsum(rec.actions[..., :3], 1),
                               rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(rec.actions[rec.chosen], spy.outputs[0].actions[0, rec.chosen].numpy())
    assert rec.first and rec.wall_ms > 0 and 0.0 <= rec.gate <= 1.0
    assert rec.package["c_cop"].shape == (3, 2, 2) and rec.package["c_event"].shape == (3,)
    # select_action replays the plan and replans when the playback length is used up
    policy.reset()
    rows = [policy.select_action(env_obs) for _ in range(policy.cfg.n_execute + 1)]
    assert len(spy.calls) == 3 and len(policy.records) == 2
    np.testing.assert_array_equal(np.stack(rows[:policy.records[0].playback]),
                                  policy.records[0].chunk[:policy.records[0].playback])
    # the executed rows become the next replan's prev_chunk
    pc = spy.calls[2]["batch"]["prev_chunk"][0]
    np.testing.assert_array_equal(pc[-8:], np.stack(rows[:8]))


def test_prev_package_none_first_then_the_chosen_one(student, env_obs, monkeypatch):
    spy = SampleSpy(student, monkeypatch)
    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2))
    policy.predict_action_chunk(env_obs)
    policy.predict_action_chunk(env_obs)
    assert spy.calls[0]["prev_package"] is None
    chosen = policy.records[0].chosen
    passed = spy.calls[1]["prev_package"]
    assert passed.shape == (1, 3, 16, 8, 8)
    assert torch.equal(passed, spy.outputs[0].contact_frames[:, chosen])
    assert torch.equal(spy.outputs[1].prev_package, passed)
    assert policy.records[0].first and not policy.records[1].first
    policy.reset()                                                      # a new episode starts over
    policy.predict_action_chunk(env_obs)
    assert spy.calls[2]["prev_package"] is None


def test_the_episode_first_scene_image_is_kept_as_rgb_start(student, env_obs, monkeypatch):
    """Every replan passes the first replan's scene image as ``rgb_start`` (what a locator with
    ``locator_frame="start"`` reads); a reset forgets it."""
    spy = SampleSpy(student, monkeypatch)
    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2))
    later = {**env_obs, "rgb": 255 - env_obs["rgb"]}
    policy.predict_action_chunk(env_obs)
    policy.predict_action_chunk(later)
    for call in spy.calls:
        np.testing.assert_array_equal(call["batch"]["rgb_start"][0], env_obs["rgb"])
    np.testing.assert_array_equal(spy.calls[1]["batch"]["rgb"][0], later["rgb"])
    policy.reset()
    policy.predict_action_chunk(later)
    np.testing.assert_array_equal(spy.calls[2]["batch"]["rgb_start"][0], later["rgb"])


def test_grip_consensus_executes_the_candidates_median_aperture(student, env_obs, monkeypatch):
    """PolicyConfig.grip_consensus: the chosen chunk's pose rows with the element-wise median of the
    candidates' aperture rows; off (the default), the chosen candidate's own apertures."""
    cand = torch.cat([chunks(aperture_end=e, n=1) for e in (0.030, 0.040, 0.050, 0.070)], 1)   # (1, 4, 16, 7)
    cand[0, :, :, 0] = torch.arange(4.0)[:, None] * 1e-3                      # tell the candidates apart
    for consensus in (False, True):
        monkeypatch.undo()
        SampleSpy(student, monkeypatch, fabricate(actions=cand, p_none=0.1))   # contact likely: no veto
        policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2, grip_consensus=consensus))
        chunk = policy.predict_action_chunk(obs_at(env_obs))
        rec = policy.records[0]
        assert not rec.veto_applied and not rec.rejected.any()
        np.testing.assert_array_equal(chunk[:, :6], cand[0, rec.chosen, :, :6].numpy())
        want = np.median(cand[0, :, :, 6].numpy(), axis=0) if consensus else cand[0, rec.chosen, :, 6].numpy()
        np.testing.assert_allclose(chunk[:, 6], want, atol=1e-7)
    assert chunk[-1, 6] == pytest.approx(0.045)


def test_aperture_rows_are_clipped_to_the_gripper_range_in_the_plan_and_the_history(student, env_obs, monkeypatch):
    """A chunk whose aperture rows leave [0, GRIPPER_MAX] (a readout extrapolating: -0.4 m was seen
    in closed loop) is executed, and recorded as the previous chunk, as the executor clips it."""
    from hapticwam.data.schema import GRIPPER_MAX
    cand = chunks(aperture_end=-0.4)
    cand[0, :, :4, 6] = 0.2                                                   # above the range, then below
    SampleSpy(student, monkeypatch, fabricate(actions=cand, p_none=0.1))       # contact likely: no veto
    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2, n_execute=8))
    rows = [policy.select_action(obs_at(env_obs)) for _ in range(8)]
    chunk = policy.records[0].chunk
    np.testing.assert_allclose(chunk[:4, 6], GRIPPER_MAX)
    assert chunk[-1, 6] == 0.0
    assert (chunk[:, 6] >= 0.0).all() and (chunk[:, 6] <= np.float32(GRIPPER_MAX)).all()
    np.testing.assert_array_equal(np.stack(rows), chunk[:8])
    hist = policy._prev_chunk(obs_at(env_obs))[-8:]
    np.testing.assert_array_equal(hist, chunk[:8])
    np.testing.assert_array_equal(chunk[:, :6], cand[0, policy.records[0].chosen, :, :6].numpy())


def test_contact_replan_replans_once_the_gripper_detects_an_object(student, env_obs, monkeypatch):
    """PolicyConfig.contact_replan: the step after the measured aperture stalls above the command
    is a replan (recorded as such), whatever is left of the plan; off, the plan plays out."""
    steps = [(0.07, 0.066), (0.066, 0.062), (0.044, 0.043), (0.044, 0.042), (0.044, 0.041), (0.044, 0.041)]
    for on in (False, True):
        monkeypatch.undo()
        spy = SampleSpy(student, monkeypatch)
        policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2, min_execute=8, contact_replan=on))
        for meas, cmd in steps:
            o = obs_at(env_obs, aperture=cmd)
            o["robot_state"] = np.array(o["robot_state"], np.float32)
            o["robot_state"][9] = meas
            policy.select_action(o)
        assert len(spy.calls) == (2 if on else 1)
        assert [r.contact_replan for r in policy.records] == ([False, True] if on else [False])
    back = ReplanRecord.from_dict(policy.records[1].to_dict())
    assert back.contact_replan
    old = policy.records[0].to_dict()
    del old["contact_replan"]                                  # a record from before the field
    assert not ReplanRecord.from_dict(old).contact_replan


def test_closing_veto_holds_the_aperture_when_contact_is_unlikely(student, env_obs, monkeypatch):
    closing = chunks(aperture_end=0.03)
    SampleSpy(student, monkeypatch, fabricate(actions=closing, p_none=0.9))      # p_contact 0.1
    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2))
    chunk = policy.predict_action_chunk(obs_at(env_obs))
    rec = policy.records[0]
    assert rec.vetoed.all() and rec.veto_applied
    np.testing.assert_allclose(rec.p_contact, 0.1, atol=1e-6)
    np.testing.assert_array_equal(chunk[:, 6], np.full(16, AP0, np.float32))     # held at the current aperture
    np.testing.assert_array_equal(chunk[:, :6], closing[0, rec.chosen, :, :6].numpy())   # pose untouched
    np.testing.assert_array_equal(rec.actions[rec.chosen], closing[0, rec.chosen].numpy())

    policy.reset()                                                      # contact likely: closing allowed
    monkeypatch.undo()
    SampleSpy(student, monkeypatch, fabricate(actions=closing, p_none=0.2))
    chunk = policy.predict_action_chunk(obs_at(env_obs))
    assert not policy.records[0].vetoed.any() and not policy.records[0].veto_applied
    assert chunk[-1, 6] == pytest.approx(0.03)

    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2, veto_source="acc"))
    monkeypatch.undo()
    SampleSpy(student, monkeypatch, fabricate(actions=closing, p_none=0.2, gate=0.3))
    chunk = policy.predict_action_chunk(obs_at(env_obs))
    assert policy.records[0].vetoed.all() and chunk[-1, 6] == pytest.approx(AP0)   # the ACC gate decides

    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2, veto=False))
    monkeypatch.undo()
    SampleSpy(student, monkeypatch, fabricate(actions=closing, p_none=0.9))
    chunk = policy.predict_action_chunk(obs_at(env_obs))
    assert policy.records[0].vetoed.all() and not policy.records[0].veto_applied   # flagged, not applied
    assert chunk[-1, 6] == pytest.approx(0.03)

    small = chunks(aperture_end=AP0 - 0.003)                            # 3 mm < veto_close_mm: not closing
    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2))
    monkeypatch.undo()
    SampleSpy(student, monkeypatch, fabricate(actions=small, p_none=0.9))
    policy.predict_action_chunk(obs_at(env_obs))
    assert not policy.records[0].vetoed.any()


def test_veto_floor_lets_pre_shaping_through_and_holds_a_closing_at_the_floor(student, env_obs, monkeypatch):
    """PolicyConfig.veto_floor_mm: narrowing that stays above the task object's grip width + floor
    (waffles: 55 mm + 10 mm) is not a closing; a closing below it, with contact unlikely, is held at
    the floor rather than at the current aperture."""
    from hapticwam.data.tasks import get_task
    floor = get_task("waffles").grip_width + 0.010
    assert floor == pytest.approx(0.065)
    cfg = PolicyConfig(flow_steps=2, veto_floor_mm=10.0)
    for end, vetoed, last in ((0.068, False, 0.068), (0.030, True, floor)):
        monkeypatch.undo()
        SampleSpy(student, monkeypatch, fabricate(actions=chunks(aperture_end=end), p_none=0.9))   # p_contact 0.1
        policy = HapticWAMPolicy(student, cfg)
        chunk = policy.predict_action_chunk(obs_at(env_obs))
        assert policy.records[0].veto_applied == vetoed
        assert chunk[-1, 6] == pytest.approx(last)
        assert chunk[0, 6] == pytest.approx(AP0)                           # rows above the floor unchanged
    with pytest.raises(ValueError, match="veto_floor_mm"):
        PolicyConfig(veto_floor_mm=-1.0)


@pytest.mark.parametrize("log_sigma, rows", [(-1.0, 8), (0.0, 8), (0.375, 6), (0.75, 4), (3.0, 4)])
def test_playback_shortens_with_predicted_uncertainty(student, env_obs, monkeypatch, log_sigma, rows):
    spy = SampleSpy(student, monkeypatch, fabricate(log_sigma=log_sigma))
    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2))
    for _ in range(rows):
        policy.select_action(env_obs)
    assert policy.records[0].playback == rows and len(spy.calls) == 1
    np.testing.assert_allclose(policy.records[0].log_sigma_mean, log_sigma)
    policy.select_action(env_obs)                                       # row rows + 1: a replan
    assert len(spy.calls) == 2


def test_screening_rejects_descent_below_the_floor_and_incoherent_closing(student, env_obs, monkeypatch):
    a = chunks(n=K)
    a[0, 0, :, 2] = -0.01                                 # candidate 0 dives 16 cm from z = 0.10
    a[0, 1, :, 6] = torch.linspace(AP0, 0.02, 16)         # candidate 1 closes 6 cm while p(none) = 0.9
    a[0, 2, :, 0] = 0.004                                  # candidates 2, 3 move sideways, coherent
    a[0, 3, :, 0] = 0.001
    SampleSpy(student, monkeypatch, fabricate(actions=a, p_none=0.9))
    policy = HapticWAMPolicy(student, PolicyConfig(flow_steps=2))
    for _ in range(9):                                     # 8 rows of the first plan, then a replan
        policy.select_action(obs_at(env_obs, z=0.10))
    rec, rec2 = policy.records
    np.testing.assert_allclose(rec.penalty_descent, [100 * (0.014 - (0.10 - 0.16)), 0, 0, 0], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(rec.penalty_contact, [0, 100 * 0.06 * 0.9, 0, 0], rtol=1e-4, atol=1e-6)
    assert rec.rejected.tolist() == [True, True, False, False]
    assert rec.chosen == 3                                 # nearest to the candidates' median (no plan yet)
    # second replan: the remainder of the previous plan picks the continuous candidate
    assert rec2.chosen == rec.chosen and rec2.continuity[rec.chosen] == pytest.approx(0.0, abs=1e-5)
    assert (rec2.continuity[2] > 0).all()
    np.testing.assert_allclose(rec2.scores, -(rec2.continuity + rec2.penalty_contact + rec2.penalty_descent),
                               rtol=1e-5, atol=1e-6)
    # every candidate rejected: the least penalised one still plays
    monkeypatch.undo()
    bad = a.clone()
    bad[0, :, :, 2] = -0.01
    bad[0, 2, :, 2] = -0.007                               # to z = -1.2 cm: rejected, least penalised
    SampleSpy(student, monkeypatch, fabricate(actions=bad, p_none=0.9))
    policy.reset()
    policy.predict_action_chunk(obs_at(env_obs, z=0.10))
    assert policy.records[0].rejected.all() and policy.records[0].chosen == 2


def test_ablation_switches_reach_sample(student, env_obs, monkeypatch):
    spy = SampleSpy(student, monkeypatch)
    for zc, za in [(False, False), (True, False), (False, True)]:
        HapticWAMPolicy(student, PolicyConfig(flow_steps=2, zero_contact=zc, zero_acc=za)).predict_action_chunk(env_obs)
        assert (spy.calls[-1]["zero_contact"], spy.calls[-1]["zero_acc"]) == (zc, za)
    assert torch.equal(spy.outputs[1].contact_frames, torch.zeros_like(spy.outputs[1].contact_frames))


def test_records_are_strict_json_and_round_trip(teacher, env_obs):
    policy = HapticWAMPolicy(teacher, PolicyConfig(flow_steps=2))
    for _ in range(10):
        policy.select_action(env_obs)
    assert len(policy.records) == 2
    for rec in policy.records:
        text = json.dumps(rec.to_dict(), allow_nan=False)
        back = ReplanRecord.from_dict(json.loads(text))
        assert back.chosen == rec.chosen and back.playback == rec.playback and back.first == rec.first
        np.testing.assert_array_equal(back.actions, rec.actions)
        np.testing.assert_array_equal(back.vetoed, rec.vetoed)
        np.testing.assert_array_equal(back.package["c_cop"], rec.package["c_cop"].astype(np.float32))  # NaN kept
        assert set(back.package) == set(rec.package)
    assert json.loads(json.dumps(policy.describe()))["kind"] == "teacher"


def test_student_ignores_tactile_keys_teacher_does_not(teacher, student, env_obs):
    altered = dict(env_obs, gel=255 - env_obs["gel"], fields=env_obs["fields"] + 1.0,
                   fields_prev=env_obs["fields_prev"] - 1.0, contact_state=env_obs["contact_state"] + 2.0)
    no_tactile = {k: v for k, v in env_obs.items() if k not in ("gel", "fields", "fields_prev", "contact_state")}
    cfg = PolicyConfig(flow_steps=2, seed=3)
    out = {}
    for name, model in (("student", student), ("teacher", teacher)):
        runs = []
        for obs in (env_obs, altered):
            p = HapticWAMPolicy(model, cfg)
            runs.append(p.predict_action_chunk(obs))
        out[name] = runs
    np.testing.assert_array_equal(out["student"][0], out["student"][1])
    assert not np.array_equal(out["teacher"][0], out["teacher"][1])
    np.testing.assert_array_equal(HapticWAMPolicy(student, cfg).predict_action_chunk(no_tactile), out["student"][0])
    with pytest.raises(ValueError, match="tactile"):
        HapticWAMPolicy(teacher, cfg).predict_action_chunk(no_tactile)


def test_same_seed_same_chunk(student, env_obs):
    p = HapticWAMPolicy(student, PolicyConfig(flow_steps=2))
    a = p.predict_action_chunk(env_obs)
    p.reset()
    np.testing.assert_array_equal(p.predict_action_chunk(env_obs), a)
    p.reset(seed=1)
    assert not np.array_equal(p.predict_action_chunk(env_obs), a)


@pytest.mark.parametrize("changes, field", [
    ({"n_candidates": 0}, "n_candidates"), ({"flow_steps": 0}, "flow_steps"), ({"n_execute": 17}, "n_execute"),
    ({"min_execute": 9}, "min_execute"), ({"sigma_high": -1.0}, "sigma_high"),
    ({"veto_threshold": 1.5}, "veto_threshold"),
    ({"veto_source": "gel"}, "veto_source"), ({"continuity_weight": -1.0}, "continuity_weight"),
    ({"screen_reject": 0.0}, "screen_reject"), ({"zero_contact": 1}, "zero_contact"),
    ({"descent_floor_z": float("nan")}, "descent_floor_z"), ({"readout_candidates": 0}, "readout_candidates"),
    ({"readout_flow_steps": True}, "readout_flow_steps")])
def test_config_validation_names_the_field(changes, field):
    with pytest.raises(ValueError, match=f"PolicyConfig.{field}"):
        PolicyConfig(**changes)


def test_config_playback_rule_and_round_trip():
    cfg = PolicyConfig(n_execute=8, min_execute=4, sigma_low=0.0, sigma_high=1.0)
    assert [cfg.playback_length(s) for s in (-2, 0, 0.25, 0.5, 0.75, 1.0, float("nan"))] == [8, 8, 7, 6, 5, 4, 4]
    assert PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        PolicyConfig.from_dict({"n_candidate": 4})


def test_sampling_is_the_readout_pair_only_for_a_wam_with_a_readout(student, env_obs, monkeypatch):
    """PolicyConfig.sampling: a WAM without an action readout replans with n_candidates /
    flow_steps whatever readout_* say (the readout case: tests/train/test_readout.py)."""
    cfg = PolicyConfig(n_candidates=3, flow_steps=2, readout_candidates=1, readout_flow_steps=1)
    assert cfg.sampling(False) == (3, 2) and cfg.sampling(True) == (1, 1)
    assert cfg.replace(readout_candidates=None, readout_flow_steps=None).sampling(True) == (3, 2)
    spy = SampleSpy(student, monkeypatch)
    policy = HapticWAMPolicy(student, cfg)
    policy.predict_action_chunk(env_obs)
    assert (spy.calls[0]["n_candidates"], spy.calls[0]["n_steps"]) == (3, 2)
    assert policy.describe()["sampling"] == {"n_candidates": 3, "flow_steps": 2}
