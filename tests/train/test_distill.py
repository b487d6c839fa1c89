"""Haptic-Imagination Distillation: ω bounds, the student's tactile independence, checkpoint kinds,
a frozen teacher, failed-episode masking, the action-only ablation, and a tiny ``distill`` run
(checkpoint, report.json, resume)."""
import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hapticwam.configs import DistillConfig, ModelConfig, WindowConfig
from hapticwam.data.episode import Episode
from hapticwam.data.manifest import DatasetWriter, episode_paths
from hapticwam.data.synthetic import synthetic_episode, write_synthetic_dataset
from hapticwam.data.windows import WindowSampler, collate, make_window
from hapticwam.models.contact_codec import SUMMARY_DIM
from hapticwam.models.dit import DiT, DiTConfig, perturb_zero_init
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.wam import TACTILE_KEYS, HapticWAM, load_wam, student_from_teacher
from hapticwam.checkpoint import CheckpointError, read_checkpoint_config, save_checkpoint
from hapticwam.train.runner import REPORT
from hapticwam.train.distill import (HID_TERMS, HIDObjective, distill, load_student, load_teacher,
                                     predict_at, step_weights, student_view)
from hapticwam.train.teacher import fit_normalizers

CFG = ModelConfig(text_dim=32, hht_width=16, acc_hidden=16, lora_rank=4, lora_alpha=4.0)
GRID = (12, 9)



def tiny_teacher(codec_scales=None, hht_norm=None, seed: int = 0) -> HapticWAM:
    """A tiny teacher whose zero-initialised parts (adaLN-Zero, LoRA B, ψ_σ, μ) are perturbed, as
    after training, so that teacher and student differ and every path carries signal."""
    torch.manual_seed(seed)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    g = torch.Generator().manual_seed(seed + 1)
    perturb_zero_init(dit, g, std=0.05)
    model = HapticWAM(CFG, student=False, codec_scales=codec_scales, hht_norm=hht_norm,
                      vae=CausalVideoVAE(VAEConfig(base_channels=8)), dit=dit)
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.add_(torch.randn(p.shape, generator=g) * 0.02)
    return model


def save_wam(model: HapticWAM, out, kind: str) -> None:
    save_checkpoint(out, model, kind, model.checkpoint_config(), model.normalizers())


@pytest.fixture(scope="module")
def teacher():
    return tiny_teacher()


@pytest.fixture(scope="module")
def batch():
    wc = WindowConfig()
    nom = Episode(*synthetic_episode("waffles", 0, "nominal", tactile_grid=GRID), None)
    fail = Episode(*synthetic_episode("carton", 1, "failure", tactile_grid=GRID), None)
    return collate([make_window(nom, 1.0, wc), make_window(nom, 2.8, wc),
                    make_window(fail, 2.5, wc), make_window(fail, 3.5, wc)])


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --- (a) ω bounds --------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(logits=st.lists(st.floats(-30, 30, allow_nan=False, width=32), min_size=15, max_size=15),
       log_sigma=st.lists(st.floats(-4, 3, allow_nan=False, width=32), min_size=21, max_size=21))
def test_omega_lies_between_exp_and_five_exp_of_minus_sigma_bar(logits, log_sigma):
    cfg = DistillConfig()
    assert (cfg.eta, cfg.rho) == (4.0, 1.0)                               # Eq. student-weights
    ev = torch.tensor(logits).reshape(1, 3, 5)
    ls = torch.tensor(log_sigma).reshape(1, 3, 7)
    w = step_weights(ev, ls, cfg).double()                                 # the function HIDObjective uses
    sigma_bar = ls.double().exp().mean(-1)                                 # mean of σ_m over the 7 groups
    lo, hi = torch.exp(-sigma_bar), 5 * torch.exp(-sigma_bar)
    assert w.shape == (1, 3)
    assert bool((w >= lo * (1 - 1e-5)).all()) and bool((w <= hi * (1 + 1e-5)).all())


def test_omega_extremes_and_objective_uses_the_same_weights(teacher):
    cfg = DistillConfig()
    ls = torch.full((1, 2, 7), math.log(0.5))                              # σ̄ = 0.5
    ev = torch.tensor([[[50.0, 0, 0, 0, 0], [-50.0, 50.0, 0, 0, 0]]])      # p(none) = 1, then 0
    w = step_weights(ev, ls, cfg)
    assert w[0, 0].item() == pytest.approx(math.exp(-0.5), rel=1e-6)
    assert w[0, 1].item() == pytest.approx(5 * math.exp(-0.5), rel=1e-6)
    obj = HIDObjective(student_from_teacher(teacher), teacher, cfg)
    assert torch.equal(obj.step_weights(ev, ls), w)


# --- (b) the student has no tactile path ------------------------------------------------------------

def test_student_outputs_ignore_every_tactile_tensor(teacher, batch):
    student = student_from_teacher(teacher)
    assert student.report_params()[1] < teacher.report_params()[1]
    ref = student.sample(batch, n_candidates=2, n_steps=2, generator=_gen(3))
    b0 = {k: torch.from_numpy(v) for k, v in batch.items() if isinstance(v, np.ndarray)}
    obs0 = student.encode_observation(b0)
    x = torch.randn((4, 10, 16, 8, 8), generator=_gen(4))
    tau = torch.full((4,), 0.4)
    with torch.no_grad():
        p0 = predict_at(student, obs0, x, tau, student.run_acc(obs0, torch.zeros(4, SUMMARY_DIM)))
    rng = np.random.default_rng(0)
    for key in TACTILE_KEYS:
        altered = dict(batch)
        v = batch[key]
        altered[key] = (rng.integers(0, 256, v.shape).astype(v.dtype) if v.dtype == np.uint8
                        else (rng.normal(size=v.shape) * 5).astype(v.dtype))
        out = student.sample(altered, n_candidates=2, n_steps=2, generator=_gen(3))
        for name in ("actions", "contact_frames", "event_probs", "log_sigma", "video", "gate", "p_evt"):
            assert torch.equal(getattr(out, name), getattr(ref, name)), (key, name)
        b1 = {k: torch.from_numpy(v) for k, v in altered.items() if isinstance(v, np.ndarray)}
        obs1 = student.encode_observation(b1)
        with torch.no_grad():
            p1 = predict_at(student, obs1, x, tau, student.run_acc(obs1, torch.zeros(4, SUMMARY_DIM)))
        assert all(torch.equal(a, b) for a, b in zip(p0, p1)), key
    assert not set(student_view(batch)) & set(TACTILE_KEYS)


# --- (c) checkpoint kinds ---------------------------------------------------------------------------

def test_checkpoint_kinds_are_checked_by_name(teacher, tmp_path):
    save_wam(teacher, tmp_path / "teacher", "teacher")
    save_wam(student_from_teacher(teacher), tmp_path / "student", "student")
    with pytest.raises(CheckpointError, match=r"'teacher' checkpoint, but a 'student'"):
        load_student(tmp_path / "teacher")
    with pytest.raises(CheckpointError, match=r"'student' checkpoint, but a 'teacher'"):
        load_teacher(tmp_path / "student")
    with pytest.raises(CheckpointError, match=r"'student' checkpoint, but a 'teacher'"):
        distill(tmp_path / "student", tmp_path / "no-data", tmp_path / "out", profile="ci", progress=False)
    save_wam(student_from_teacher(teacher), tmp_path / "mislabelled", "teacher")
    with pytest.raises(CheckpointError, match="student"):
        load_teacher(tmp_path / "mislabelled")
    assert not load_teacher(tmp_path / "teacher").student and load_student(tmp_path / "student").student


# --- (d) frozen teacher --------------------------------------------------------------------------

def test_teacher_gets_no_gradients_and_keeps_its_weights(teacher, batch):
    student = student_from_teacher(teacher)
    obj = HIDObjective(student, teacher, DistillConfig())
    assert set(obj.state_dict()) == set(student.state_dict())             # checkpoints are student-only
    assert {id(p) for p in obj.parameters()} == {id(p) for p in student.parameters()}
    before_t = {k: v.clone() for k, v in teacher.state_dict().items()}
    before_s = {k: v.clone() for k, v in student.state_dict().items()}
    opt = torch.optim.AdamW([p for g in student.param_groups(DistillConfig()) for p in g["params"]], lr=1e-2)
    loss, m = obj(batch, generator=_gen(0))
    assert set(HID_TERMS) | {"loss", "omega_min", "omega_max", "omega_mean"} <= set(m)
    assert all(math.isfinite(v) for v in m.values())
    loss.backward()
    assert not teacher.training
    assert all(not p.requires_grad and p.grad is None for p in teacher.parameters())
    grads = {n: p.grad for n, p in student.named_parameters() if p.requires_grad}
    assert all(g is not None for g in grads.values()), [n for n, g in grads.items() if g is None][:5]
    assert any(bool(g.abs().sum() > 0) for n, g in grads.items() if n.startswith("heads.sigma"))
    assert any(bool(g.abs().sum() > 0) for n, g in grads.items() if "lora" in n)
    opt.step()
    assert all(torch.equal(before_t[k], v) for k, v in teacher.state_dict().items())
    assert any(not torch.equal(before_s[k], v) for k, v in student.state_dict().items())


def test_readout_term_trains_only_the_uncertainty_head(teacher, batch):
    """λ'_σ L_con^ro reads detached hidden states: its gradient reaches ψ_σ and nothing else."""
    student = student_from_teacher(teacher)
    obj = HIDObjective(student, teacher, DistillConfig())
    cfg_no_ro = DistillConfig(lambda_sigma_ro=0.0)
    obj0 = HIDObjective(student, teacher, cfg_no_ro)
    params = [(n, p) for n, p in student.named_parameters() if p.requires_grad]
    g1 = torch.autograd.grad(obj(batch, generator=_gen(1))[0], [p for _, p in params], allow_unused=True)
    g0 = torch.autograd.grad(obj0(batch, generator=_gen(1))[0], [p for _, p in params], allow_unused=True)
    for (n, _), a, b in zip(params, g1, g0):
        a = torch.zeros(()) if a is None else a
        b = torch.zeros(()) if b is None else b
        if n.startswith("heads.sigma"):
            assert bool((a - b).abs().sum() > 0), n
        else:
            assert torch.allclose(a, b, atol=1e-7), n


# --- (e) failed episodes -----------------------------------------------------------------------------

def test_failed_episodes_have_no_action_loss_but_are_matched_to_the_teacher(teacher, batch):
    failed = {k: v[2:] for k, v in batch.items()}                          # the two failure windows
    assert np.all(failed["action_weight"] == 0)
    obj = HIDObjective(student_from_teacher(teacher), teacher, DistillConfig())
    loss, m = obj(failed, generator=_gen(2))
    assert m["l_act"] == 0.0
    assert m["l_beh"] > 0.0 and m["l_traj"] > 0.0
    _, m_all = obj(batch, generator=_gen(2))
    assert m_all["l_act"] > 0.0


def test_windows_without_tactile_keep_only_action_matching(teacher, batch):
    """No tactile recording: no contact/event targets from the teacher, but L_beh still applies."""
    none = dict(batch, has_tactile=np.zeros_like(batch["has_tactile"]))
    obj = HIDObjective(student_from_teacher(teacher), teacher, DistillConfig())
    loss, m = obj(none, generator=_gen(3))
    assert m["l_traj"] == m["l_evt_kl"] == m["l_w"] == m["l_con_ro"] == m["l_acc"] == 0.0
    assert m["l_beh"] > 0.0 and math.isfinite(m["loss"]) and all(math.isfinite(v) for v in m.values())
    loss.backward()


# --- (f) action-only ablation -------------------------------------------------------------------------

def test_action_only_removes_exactly_the_traj_and_event_terms(teacher, batch):
    student = student_from_teacher(teacher)
    cfg = DistillConfig()
    full = HIDObjective(student, teacher, cfg)
    ao = HIDObjective(student, teacher, cfg, action_only=True)
    l_full, m_full = full(batch, generator=_gen(5))
    l_ao, m_ao = ao(batch, generator=_gen(5))
    assert m_full["l_traj"] > 0 and m_full["l_evt_kl"] > 0
    # every other term (and the ω statistics) is the same computation at the same draws
    assert {k: v for k, v in m_full.items() if k != "loss"} == {k: v for k, v in m_ao.items() if k != "loss"}
    assert float((l_full - l_ao).detach()) == pytest.approx(m_full["l_traj"] + m_full["l_evt_kl"], rel=1e-5)
    # Eq. student-loss with the paper's weights, and the ablation without its two terms
    rest = (m_full["l_beh"] + m_full["l_acc"] + cfg.lambda_gt * (m_full["l_act"] + m_full["l_vid"] + m_full["l_w"])
            + cfg.lambda_sigma_ro * m_full["l_con_ro"])
    assert m_full["loss"] == pytest.approx(rest + m_full["l_traj"] + m_full["l_evt_kl"], rel=1e-5)
    assert m_ao["loss"] == pytest.approx(rest, rel=1e-5)


def test_merged_teacher_gives_the_same_targets(teacher, batch):
    import copy
    from hapticwam.models.lora import merge_lora_
    merged = copy.deepcopy(teacher)
    assert merge_lora_(merged.backbone) > 0
    student = student_from_teacher(teacher)
    _, m = HIDObjective(student, teacher, DistillConfig())(batch, generator=_gen(7))
    _, m2 = HIDObjective(student, merged, DistillConfig())(batch, generator=_gen(7))
    for k in ("l_traj", "l_evt_kl", "l_beh", "omega_mean"):
        assert m2[k] == pytest.approx(m[k], rel=1e-3, abs=1e-6), k


# --- (g) the distill run ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill") / "data"
    write_synthetic_dataset(root, tactile_grid=GRID)
    return root


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill") / "rollouts"
    w = DatasetWriter(root, {"name": "rollouts", "collect": {"val_fraction": 0.0}}, ["test"])
    a, m = synthetic_episode("egg", 7, "failure", tactile_grid=GRID)
    w.add("egg-rollout-007", a, m)
    w.finalize()
    return root


@pytest.fixture(scope="module")
def teacher_dir(dataset, tmp_path_factory):
    codec, norm = fit_normalizers(WindowSampler(episode_paths(dataset, split="train")), n=16)
    out = tmp_path_factory.mktemp("distill") / "teacher"
    save_wam(tiny_teacher(codec, norm), out, "teacher")
    return out


@pytest.fixture(scope="module")
def distilled(teacher_dir, dataset, rollouts, tmp_path_factory):
    out = tmp_path_factory.mktemp("distill") / "student"
    report = distill(teacher_dir, dataset, out, rollouts=[rollouts], profile="ci", progress=False)
    return out, report


REPORT_KEYS = {"kind", "profile", "stage", "action_only", "steps", "batch_size", "teacher", "data", "hid",
               "params", "val_loss", "val_hid", "omega", "event", "action", "teacher_val", "initial", "final",
               "baselines", "learning_works", "timing", "checkpoint"}


def test_distill_writes_student_checkpoint_and_report(distilled, teacher_dir, dataset):
    out, report = distilled
    assert read_checkpoint_config(out, expected_kind="student")["config"]["stage"] == "distill"
    student = load_wam(out, expected_kind="student")
    assert student.student
    teacher = load_teacher(teacher_dir)
    assert student.normalizers() == teacher.normalizers()
    on_disk = json.loads((out / REPORT).read_text())
    assert set(on_disk) == REPORT_KEYS
    assert on_disk["kind"] == "student" and on_disk["action_only"] is False and on_disk["steps"] == 8
    assert on_disk["data"]["train_episodes"] == len(episode_paths(dataset, split="train")) + 1
    assert on_disk["data"]["train_episodes_zero_action_weight"] >= 4          # 3 failures + the rollout
    for k in ("loss",) + HID_TERMS:
        assert set(on_disk["val_hid"][k]) == {"initial", "final"} and math.isfinite(on_disk["val_hid"][k]["final"])
    assert "l_act" in on_disk["val_loss"] and math.isfinite(on_disk["val_loss"]["loss"]["final"])
    om = on_disk["omega"]["val"]
    assert 0 < om["min"] <= om["mean"] <= om["max"] <= 5.0
    assert set(on_disk["omega"]["train"]) == {"min", "max", "mean"}
    for k in ("event_accuracy", "event_macro_f1", "event_majority_accuracy", "event_majority_macro_f1"):
        assert 0.0 <= on_disk["event"][k] <= 1.0
    for k in ("action_mse_sampled", "action_mse_x0", "action_mse_repeat_last"):
        assert on_disk["action"][k] >= 0.0 and on_disk["teacher_val"][k] >= 0.0
    assert isinstance(on_disk["learning_works"], bool)
    lines = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if "loss" in r] == [2, 4, 6, 8]
    assert all(k in lines[-1] for k in HID_TERMS) and "eval/hid/l_traj" in lines[-1]
    tr, tot = on_disk["params"]["trainable"], on_disk["params"]["total"]
    assert 0 < tr < tot and student.report_params() == (tr, tot)


def test_distill_resume_after_interruption_matches_the_uninterrupted_run(distilled, teacher_dir, dataset, rollouts,
                                                                         tmp_path, monkeypatch):
    out, report = distilled
    n_lines = len((out / "metrics.jsonl").read_text().splitlines())
    again = distill(teacher_dir, dataset, out, rollouts=[rollouts], profile="ci", resume=True, progress=False)
    assert again["steps"] == 8 and again["final"] == report["final"]           # nothing left to do
    assert len((out / "metrics.jsonl").read_text().splitlines()) == n_lines

    import hapticwam.train.distill as D
    real = D.StepBatches.__call__

    def cut(self, step):
        if step == 5:                                                          # after the step-4 checkpoint
            raise KeyboardInterrupt
        return real(self, step)

    monkeypatch.setattr(D.StepBatches, "__call__", cut)
    with pytest.raises(KeyboardInterrupt):
        distill(teacher_dir, dataset, tmp_path / "cut", rollouts=[rollouts], profile="ci", progress=False)
    monkeypatch.setattr(D.StepBatches, "__call__", real)
    assert read_checkpoint_config(tmp_path / "cut", expected_kind="student")["extra"]["step"] == 4
    resumed = distill(teacher_dir, dataset, tmp_path / "cut", rollouts=[rollouts], profile="ci", resume=True,
                      progress=False)
    assert resumed["steps"] == 8
    assert resumed["final"] == report["final"] and resumed["val_hid"] == report["val_hid"]
    with pytest.raises(CheckpointError, match="action_only"):
        distill(teacher_dir, dataset, out, profile="ci", resume=True, action_only=True, progress=False)


def test_distill_action_only_ablation(teacher_dir, dataset, tmp_path):
    from hapticwam.configs import get_profile
    short = get_profile("ci").replace("distill", steps=2, eval_every=2, ckpt_every=2)
    ao = distill(teacher_dir, dataset, tmp_path / "ao", action_only=True, config=short, progress=False)
    assert ao["action_only"] is True and ao["kind"] == "student" and ao["steps"] == 2
    assert "l_traj" not in ao["hid"]["terms"] and "l_beh" in ao["hid"]["terms"]
    doc = read_checkpoint_config(tmp_path / "ao", expected_kind="student")
    assert doc["config"]["action_only"] is True and load_student(tmp_path / "ao").student
