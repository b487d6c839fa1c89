"""The action readout of a frozen WAM: features, fit, checkpoint, reuse / refusal, determinism,
and HapticWAM.sample reading its actions from the readout."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from hapticwam.configs import ModelConfig
from hapticwam.data.manifest import read_manifest
from hapticwam.data.synthetic import write_synthetic_dataset
from hapticwam.models.contact_codec import decode_action_rows
from hapticwam.models.dit import DiT, DiTConfig, perturb_zero_init
from hapticwam.models.readout import ActionReadout, ReadoutConfig
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.wam import HapticWAM, load_wam
from hapticwam.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from hapticwam.train.readout import ReadoutTrainConfig, chunk_errors, extract_features, train_readout

GRID = (12, 9)
CFG = ModelConfig(text_dim=32, hht_width=16, acc_hidden=16, lora_rank=4, lora_alpha=4.0)
TCFG = ReadoutTrainConfig(steps=30, windows_per_episode=3, batch_size=16)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("ro") / "data", tactile_grid=GRID)


@pytest.fixture(scope="module")
def wam_dir(tmp_path_factory):
    torch.manual_seed(0)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    perturb_zero_init(dit, torch.Generator().manual_seed(1), std=0.05)
    m = HapticWAM(CFG, student=False, vae=CausalVideoVAE(VAEConfig(base_channels=8)), dit=dit)
    out = tmp_path_factory.mktemp("ro") / "teacher"
    save_checkpoint(out, m, "teacher", m.checkpoint_config(), m.normalizers())
    return out


@pytest.fixture(scope="module")
def fitted(dataset, wam_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ro") / "teacher_ro"
    return out, train_readout(wam_dir, dataset, out, TCFG, ReadoutConfig(hidden_pcs=4, width=32, layers=2),
                              progress=False)


def test_features_cover_every_successful_nominal_window(dataset, wam_dir):
    model = load_wam(wam_dir)
    f = extract_features(model, dataset, "train", TCFG, progress=False)
    n_eps = sum(1 for e in read_manifest(dataset)["episodes"] if e["split"] == "train" and e["kind"] == "nominal"
                and e["outcome"]["success"])
    n = n_eps * TCFG.windows_per_episode
    assert f["state"].shape[0] == f["target"].shape[0] == n and f["target"].shape[1:] == (16, 7)
    assert f["pooled"].shape == (n, model.layout.n_frames * 32) and np.isfinite(f["pooled"]).all()
    again = extract_features(load_wam(wam_dir), dataset, "train", TCFG, progress=False)
    assert all(np.array_equal(f[k], again[k]) for k in f)          # same seed, same features


def test_train_readout_writes_a_loadable_wam_and_reuses_or_refuses(fitted, dataset, wam_dir, tmp_path):
    out, report = fitted
    assert report["kind"] == "teacher" and report["train_windows"] > 0 and report["steps"] == TCFG.steps
    assert report["train_loss_last"] < report["train_loss_first"]
    assert set(report["val_readout"]) == set(report["val_wam_x0"]) == {"pos_mm", "aperture_mm"}
    m = load_wam(out, expected_kind="teacher")
    assert isinstance(m.readout, ActionReadout) and m.readout.cfg.hidden_pcs == 4
    # the WAM's own weights are the source's
    src, _, _, _ = load_checkpoint(wam_dir)
    got = m.state_dict()
    assert all(torch.equal(src[k], got[k]) for k in src)
    assert train_readout(wam_dir, dataset, out, TCFG, ReadoutConfig(hidden_pcs=4, width=32, layers=2),
                         progress=False) == report                 # a finished run is reused
    before = (out / "weights.safetensors").read_bytes()
    with pytest.raises(CheckpointError, match="another readout run"):
        train_readout(wam_dir, dataset, out, TCFG, ReadoutConfig(hidden_pcs=2, width=32, layers=2), progress=False)
    assert (out / "weights.safetensors").read_bytes() == before     # nothing on disk lost
    with pytest.raises(CheckpointError, match="already has an action readout.*--refit"):
        train_readout(out, dataset, tmp_path / "x", TCFG, progress=False)


def test_same_seed_same_readout(fitted, dataset, wam_dir, tmp_path):
    out, report = fitted
    again = train_readout(wam_dir, dataset, tmp_path / "again", TCFG, ReadoutConfig(hidden_pcs=4, width=32, layers=2),
                          progress=False)
    a, b = load_wam(out).readout.state_dict(), load_wam(tmp_path / "again").readout.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert again["val_readout"] == report["val_readout"]


def _obs_batch(dataset):
    from hapticwam.data.episode import load_episode
    from hapticwam.data.manifest import episode_paths
    from hapticwam.data.windows import collate, make_window
    from hapticwam.configs import WindowConfig
    ep = load_episode(episode_paths(dataset, split="train")[0])
    b = collate([make_window(ep, 0.5, WindowConfig()), make_window(ep, 1.5, WindowConfig())])
    b["rgb"] = b["rgb"][:, 0]
    return b


def test_sample_reads_actions_from_the_readout(fitted, dataset):
    out, _ = fitted
    m = load_wam(out)
    b = _obs_batch(dataset)
    ro = m.readout
    with torch.no_grad():                         # a readout that always answers one chunk
        ro.net[-1].weight.zero_()
        ro.net[-1].bias.zero_()
        ro.target_mean.copy_(torch.linspace(-0.01, 0.01, 112))
    s = m.sample(b, n_candidates=3, n_steps=2, generator=torch.Generator().manual_seed(0))
    prev = torch.as_tensor(b["prev_chunk"]).float()
    want = decode_action_rows(ro.target_mean.reshape(1, 16, 7).expand(2, 16, 7), prev, "target")
    assert s.actions.shape == (2, 3, 16, 7)
    assert torch.allclose(s.actions, want[:, None].expand(2, 3, 16, 7), atol=1e-6)
    m.attach_readout(None)                        # the flow's own actions again
    own = m.sample(b, n_candidates=3, n_steps=2, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(own.actions, s.actions)


def test_the_readout_sees_the_imagined_contact(fitted, dataset):
    m = load_wam(fitted[0])
    b = _obs_batch(dataset)
    intact = m.sample(b, n_candidates=2, n_steps=2, generator=torch.Generator().manual_seed(0))
    zero = m.sample(b, n_candidates=2, n_steps=2, zero_contact=True, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(intact.actions, zero.actions)


def test_readout_shape_errors_and_config_round_trip():
    ro = ActionReadout(ReadoutConfig(hidden_pcs=2, width=8, layers=1), state_dim=5, hidden_dim=12)
    again = ActionReadout.from_config(json.loads(json.dumps(ro.config_dict())))
    assert again.cfg == ro.cfg and again.in_dim == ro.in_dim
    with pytest.raises(ValueError, match=r"expected state \(B, 5\)"):
        ro(torch.zeros(2, 4), torch.zeros(2), torch.zeros(2, 3, 4), torch.zeros(2), torch.zeros(2, 5))
    with pytest.raises(ValueError, match="hidden_pcs"):
        ReadoutConfig(hidden_pcs=-1)


def test_fit_normalisation_floors_constant_targets():
    ro = ActionReadout(ReadoutConfig(hidden_pcs=2, width=8, layers=1), state_dim=3, hidden_dim=6)
    g = torch.Generator().manual_seed(0)
    n = 50
    state, pooled = torch.randn(n, 3, generator=g), torch.randn(n, 6, generator=g)
    task, gate, p_evt = torch.zeros(n, dtype=torch.long), torch.rand(n, generator=g), torch.rand(n, 5, generator=g)
    target = torch.zeros(n, 16, 7)                # a still expert: every column constant
    ro.fit_normalisation(pooled, lambda: ro.raw_features(state, task, pooled, gate, p_evt), target)
    std = ro.target_std.reshape(16, 7)
    assert torch.allclose(std[:, :3], torch.full((16, 3), 1e-3)) and torch.allclose(std[:, 3:6], torch.full((16, 3), 1e-2))
    assert (ro.feat_std >= 1e-2).all()            # the constant task one-hot columns are floored too
    # principal axes are orthonormal
    assert torch.allclose(ro.pc_axes.T @ ro.pc_axes, torch.eye(2), atol=1e-5)


def test_chunk_errors_by_hand():
    t = np.zeros((1, 16, 7))
    p = t.copy()
    p[..., 0] = 0.003                             # 3 mm off in x on every row
    p[..., 6] = 0.001
    e = chunk_errors(p, t)
    assert e["pos_mm"] == pytest.approx(3.0) and e["aperture_mm"] == pytest.approx(1.0)


def test_the_policy_monitors_the_readout_inputs(fitted, dataset):
    from hapticwam.configs import PolicyConfig
    from hapticwam.policy.replan import HapticWAMPolicy
    b = _obs_batch(dataset)
    obs = {"rgb": b["rgb"][0], "robot_state": b["robot_state"][0], "wrench_hist": b["wrench_hist"][0],
           "prev_action": b["prev_chunk"][0][-1].copy(), "t": 0.5, "task": "waffles",
           **{k: b[k][0] for k in ("gel", "fields", "fields_prev", "contact_state")}}
    m = load_wam(fitted[0])
    policy = HapticWAMPolicy(m, PolicyConfig(flow_steps=2, n_candidates=2))
    policy.reset(0)
    row = policy.select_action(obs)
    assert row.shape == (7,) and np.isfinite(row).all()
    summary = policy.monitor.summary()
    assert summary["replans_checked"] == 1 and "readout_inputs" in summary["max_sigma"]
    s = m.sample(b, n_candidates=2, n_steps=2, generator=torch.Generator().manual_seed(0))
    assert s.readout_inputs.shape == (2, 2, m.readout.in_dim)


def test_a_wam_with_a_readout_replans_with_the_readout_sampling(fitted, dataset, monkeypatch):
    """PolicyConfig.readout_candidates / readout_flow_steps (default 1 and 1) replace n_candidates /
    flow_steps for a WAM with an action readout; None falls back to those."""
    from hapticwam.configs import PolicyConfig
    from hapticwam.policy.replan import HapticWAMPolicy
    b = _obs_batch(dataset)
    obs = {"rgb": b["rgb"][0], "robot_state": b["robot_state"][0], "wrench_hist": b["wrench_hist"][0],
           "prev_action": b["prev_chunk"][0][-1].copy(), "t": 0.5, "task": "waffles",
           **{k: b[k][0] for k in ("gel", "fields", "fields_prev", "contact_state")}}
    m = load_wam(fitted[0])
    calls = []
    orig = m.sample
    monkeypatch.setattr(m, "sample", lambda batch, **kw: calls.append(kw) or orig(batch, **kw))
    for cfg, want in ((PolicyConfig(n_candidates=3, flow_steps=2), (1, 1)),
                      (PolicyConfig(n_candidates=3, flow_steps=2, readout_flow_steps=None), (1, 2)),
                      (PolicyConfig(n_candidates=3, flow_steps=2, readout_candidates=None,
                                    readout_flow_steps=None), (3, 2))):
        policy = HapticWAMPolicy(m, cfg)
        rec_before = len(calls)
        policy.predict_action_chunk(obs)
        assert (calls[rec_before]["n_candidates"], calls[rec_before]["n_steps"]) == want
        assert (policy.n_candidates, policy.flow_steps) == want
        assert policy.records[0].actions.shape[0] == want[0]


def test_a_fine_tune_leaves_the_readout_behind(fitted, dataset, tmp_path):
    from hapticwam.configs import get_profile
    from hapticwam.checkpoint import read_checkpoint_config
    from hapticwam.train.teacher import train_teacher
    train_teacher(dataset, None, tmp_path / "ft", config=get_profile("ci"), finetune_from=fitted[0], progress=False)
    assert "readout" not in read_checkpoint_config(tmp_path / "ft", "teacher")["config"]
    assert load_wam(tmp_path / "ft").readout is None     # its features moved: refit with train-readout


@pytest.fixture(scope="module")
def touch_fitted(dataset, wam_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ro") / "teacher_touch"
    train_readout(wam_dir, dataset, out, TCFG, ReadoutConfig(hidden_pcs=4, width=32, layers=2, touch=True),
                  progress=False)
    return out


def test_a_touch_readout_reads_the_felt_and_the_imagined_contact(touch_fitted, dataset):
    from hapticwam.models.contact_codec import SUMMARY_DIM
    m = load_wam(touch_fitted)
    assert m.readout.cfg.touch and m.readout.touch_dim == SUMMARY_DIM + 2 * 11      # teacher: + both pads
    b = _obs_batch(dataset)
    g = lambda: torch.Generator().manual_seed(0)                                # noqa: E731
    intact = m.sample(b, n_candidates=2, n_steps=2, generator=g())
    assert intact.readout_inputs.shape == (2, 2, m.readout.in_dim)
    pressed = dict(b, contact_state=np.asarray(b["contact_state"]) + 1.0)       # other felt contact only
    felt = m.sample(pressed, n_candidates=2, n_steps=2, generator=g())
    z = m.readout.in_dim - 2 * 11
    assert not torch.allclose(felt.readout_inputs[..., z:], intact.readout_inputs[..., z:])
    assert not torch.allclose(felt.actions, intact.actions)
    # zero_acc takes the imagined package's summary away from the readout as well as from ACC
    no_acc = m.sample(b, n_candidates=2, n_steps=2, zero_acc=True, generator=g())
    s = slice(z - SUMMARY_DIM, z)
    raw = no_acc.readout_inputs[..., s] * m.readout.feat_std[s] + m.readout.feat_mean[s]
    assert torch.allclose(raw, torch.zeros_like(raw), atol=1e-5)
    assert not torch.allclose(no_acc.actions, intact.actions)


def test_a_students_touch_readout_reads_only_the_imagined_contact(dataset, tmp_path):
    from hapticwam.models.contact_codec import SUMMARY_DIM
    torch.manual_seed(0)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    perturb_zero_init(dit, torch.Generator().manual_seed(1), std=0.05)
    s = HapticWAM(CFG, student=True, vae=CausalVideoVAE(VAEConfig(base_channels=8)), dit=dit)
    save_checkpoint(tmp_path / "student", s, "student", s.checkpoint_config(), s.normalizers())
    train_readout(tmp_path / "student", dataset, tmp_path / "student_ro", TCFG,
                  ReadoutConfig(hidden_pcs=2, width=32, layers=2, touch=True), progress=False)
    m = load_wam(tmp_path / "student_ro", expected_kind="student")
    assert m.readout.touch_dim == SUMMARY_DIM
    b = {k: v for k, v in _obs_batch(dataset).items() if k not in ("gel", "fields", "fields_prev", "contact_state")}
    out = m.sample(b, n_candidates=2, n_steps=2, generator=torch.Generator().manual_seed(0))
    assert out.actions.shape == (2, 2, 16, 7) and torch.isfinite(out.actions).all()


def test_a_touch_readout_needs_its_touch_inputs():
    ro = ActionReadout(ReadoutConfig(hidden_pcs=2, width=8, layers=1, touch=True), state_dim=5, hidden_dim=12,
                       touch_dim=7)
    again = ActionReadout.from_config(json.loads(json.dumps(ro.config_dict())))
    assert again.touch_dim == 7 and again.in_dim == ro.in_dim == 5 + 3 + 1 + 5 + 2 + 7
    args = (torch.zeros(2, 5), torch.zeros(2), torch.zeros(2, 12), torch.zeros(2), torch.zeros(2, 5))
    with pytest.raises(ValueError, match=r"expected touch inputs \(B, 7\), got None"):
        ro(*args)
    assert ro(*args, torch.zeros(2, 7)).shape == (2, 16, 7)
    # a readout without touch ignores the argument (and the older checkpoints have no touch_dim)
    plain = ActionReadout.from_config({"cfg": {"hidden_pcs": 2, "width": 8, "layers": 1}, "state_dim": 5,
                                       "hidden_dim": 12})
    assert plain.touch_dim == 0 and plain(*args).shape == (2, 16, 7)


def test_close_windows_add_anchors_around_the_closing(dataset, wam_dir):
    from hapticwam.data.episode import load_episode
    from hapticwam.data.manifest import episode_paths
    from hapticwam.train.readout import closing_span
    ep = load_episode(episode_paths(dataset, split="train")[0])
    t0, t1 = closing_span(ep)
    ap = np.asarray(ep.arrays["action/value"])[:, -1]
    t = np.asarray(ep.arrays["action/t"])
    assert 0.0 < t0 < t1 < t[-1]
    i0, i1 = np.searchsorted(t, t0), np.searchsorted(t, t1)
    assert ap[i0] > ap[i1] + 1e-3 and (np.diff(ap[i0:i1 + 1]) < 0).all()   # the aperture's last fall
    assert closing_span(ep, min_step_m=1.0) == (t[0], t[-1])              # no fall: the whole episode
    model = load_wam(wam_dir)
    plain = extract_features(model, dataset, "train", TCFG, progress=False)
    more = extract_features(model, dataset, "train", dataclasses.replace(TCFG, close_windows=2), progress=False)
    assert len(more["state"]) == len(plain["state"]) + 2 * len(plain["state"]) // TCFG.windows_per_episode
    with pytest.raises(ValueError, match="ReadoutTrainConfig"):
        ReadoutTrainConfig(close_windows=-1)


def test_cli_set_reaches_the_readout_fit(dataset, wam_dir, tmp_path, capsys):
    """``hapticwam train-readout --set readout.steps=3``: the fit runs the overridden steps on the
    profile's readout section (ci: 4 windows per episode)."""
    from hapticwam.cli import main
    out = tmp_path / "cli_ro"
    assert main(["train-readout", "--model", str(wam_dir), "--data", str(dataset), "--out", str(out),
                 "--profile", "ci", "--hidden-pcs", "2", "--set", "readout.steps=3"]) == 0
    report = json.loads((out / "readout.json").read_text())
    assert report["steps"] == 3 and json.loads(capsys.readouterr().out)["steps"] == 3
    run = json.loads((out / "config.json").read_text())["config"]["readout_run"]["readout_train"]
    assert (run["steps"], run["windows_per_episode"], run["max_episodes"]) == (3, 4, 4)


def test_the_aperture_quantile_loss_is_l1_at_the_median_and_firmer_below():
    from hapticwam.train.readout import readout_loss
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(8, 16 * 7, generator=g), torch.randn(8, 16 * 7, generator=g)
    assert torch.equal(readout_loss(pred, target), (target - pred).abs().mean())
    assert torch.equal(readout_loss(pred, target, 0.5), (target - pred).abs().mean())
    wide, narrow = target.clone(), target.clone()
    wide[:, 6::7] += 1.0                                             # every aperture 1 sigma too wide
    narrow[:, 6::7] -= 1.0                                           # ... or too narrow
    assert readout_loss(wide, target, 0.3) > readout_loss(narrow, target, 0.3)
    assert readout_loss(wide, target, 0.3) == pytest.approx(2 * 0.7 * 16 / 112)
    assert readout_loss(wide, target, 0.5) == readout_loss(narrow, target, 0.5)
    with pytest.raises(ValueError, match="ReadoutTrainConfig.aperture_quantile must be in"):
        ReadoutTrainConfig(aperture_quantile=1.0)


def test_a_lower_aperture_quantile_fits_a_firmer_grip(dataset, wam_dir):
    """On the same features, the readout fitted at the 0.2 quantile of the aperture predicts
    narrower apertures than the median fit, and its pose channels stay close to it."""
    from hapticwam.train.readout import fit_readout, predict
    f = extract_features(load_wam(wam_dir), dataset, "train", TCFG, progress=False)
    cfg = ReadoutConfig(hidden_pcs=4, width=32, layers=2)
    tcfg = dataclasses.replace(TCFG, steps=300, feature_noise=0.0)
    med, _ = fit_readout(f, cfg, tcfg, progress=False)
    firm, _ = fit_readout(f, cfg, dataclasses.replace(tcfg, aperture_quantile=0.2), progress=False)
    pm, pf = predict(med, f), predict(firm, f)
    spread = float(np.abs(f["target"][..., 6]).mean())
    assert (pm[..., 6] - pf[..., 6]).mean() > 0.1 * spread


def test_successful_rollouts_join_the_training_windows(dataset, wam_dir, tmp_path):
    """train_readout(rollouts=...): the successful episodes of a rollout dataset add their windows
    to the fit (validation stays the demonstrations'); another rollout set is refused; a directory
    that is not a dataset is a one-line error naming it."""
    cfg = ReadoutConfig(hidden_pcs=4, width=32, layers=2)
    base = train_readout(wam_dir, dataset, tmp_path / "base", TCFG, cfg, progress=False)
    n_ok = sum(1 for e in read_manifest(dataset)["episodes"] if e["split"] == "train" and e["kind"] == "nominal"
               and e["outcome"]["success"])
    out = tmp_path / "with"
    rep = train_readout(wam_dir, dataset, out, TCFG, cfg, progress=False, rollouts=[dataset])
    assert base["rollout_windows"] == 0 and rep["rollout_windows"] == n_ok * TCFG.windows_per_episode
    assert rep["train_windows"] == base["train_windows"] + rep["rollout_windows"]
    assert rep["val_windows"] == base["val_windows"]
    assert (out / "state" / "features_rollouts0.npz").is_file()
    with pytest.raises(CheckpointError, match="another readout run"):
        train_readout(wam_dir, dataset, out, TCFG, cfg, progress=False)
    with pytest.raises(ValueError, match=r"nowhere/manifest.json: not found"):
        train_readout(wam_dir, dataset, tmp_path / "x", TCFG, cfg, progress=False, rollouts=[tmp_path / "nowhere"])


def test_grip_relabelled_rollouts_join_the_fit_failed_ones_by_their_grip_rows(dataset, wam_dir, tmp_path,
                                                                              grip_rollouts):
    rolls = grip_rollouts(tmp_path / "rolls")
    assert [e["outcome"]["success"] for e in read_manifest(rolls)["episodes"]] == [True, False]
    ro = ReadoutConfig(hidden_pcs=2, width=32, layers=2)
    plain = train_readout(wam_dir, dataset, tmp_path / "plain", TCFG, ro, progress=False, rollouts=[rolls])
    assert plain["rollout_windows"] == TCFG.windows_per_episode               # the placed one only
    tcfg = dataclasses.replace(TCFG, relabel_rollouts=True)
    report = train_readout(wam_dir, dataset, tmp_path / "dagger", tcfg, ro, progress=False, rollouts=[rolls])
    assert report["rollout_windows"] == 2 * TCFG.windows_per_episode          # the crushed one too
    with np.load(tmp_path / "dagger" / "state" / "features_rollouts0.npz") as z:
        weight, target = z["weight"], z["target"]
    n = TCFG.windows_per_episode
    assert weight.shape == target.shape == (2 * n, 16, 7)
    assert (weight[:n] == 1).all()                                            # placed: every element
    failed = weight[n:]
    assert failed[..., :6].sum() == 0 and failed[..., 6].sum() > 0            # crushed: relabelled grip rows only
    with pytest.raises(ValueError, match="relabel_rollouts.*--rollouts"):
        train_readout(wam_dir, dataset, tmp_path / "none", tcfg, ro, progress=False)


def test_readout_loss_weights_elements():
    pred, target = torch.zeros(2, 14), torch.ones(2, 14)
    target[0] = 3.0
    w = torch.zeros(2, 14)
    w[1] = 1.0
    from hapticwam.train.readout import readout_loss
    assert float(readout_loss(pred, target)) == pytest.approx(2.0)
    assert float(readout_loss(pred, target, weight=w)) == pytest.approx(1.0)
    assert float(readout_loss(pred, target, weight=torch.zeros(2, 14))) == 0.0


def test_refit_replaces_a_readout_on_the_same_wam_features(fitted, dataset, wam_dir, tmp_path):
    out, report = fitted
    ro = ReadoutConfig(hidden_pcs=4, width=32, layers=2)
    again = train_readout(out, dataset, tmp_path / "re", TCFG, ro, progress=False, refit=True)
    with np.load(out / "state" / "features_train.npz") as a, np.load(tmp_path / "re" / "state" / "features_train.npz") as b:
        assert all(np.array_equal(a[k], b[k]) for k in ("state", "pooled", "summary", "target"))
    assert again["val_readout"] == report["val_readout"]             # same features, same seed: same fit
    src, _, _, _ = load_checkpoint(wam_dir)
    got = load_wam(tmp_path / "re").state_dict()
    assert all(torch.equal(src[k], got[k]) for k in src)
    cfg = json.loads((tmp_path / "re" / "config.json").read_text())["config"]
    assert cfg["readout_run"]["replaces_readout"] is True


def test_a_readout_keeps_the_replan_settings_its_wam_recorded(dataset, wam_dir, tmp_path):
    import shutil
    legacy = tmp_path / "legacy"
    shutil.copytree(wam_dir, legacy)
    doc = json.loads((legacy / "config.json").read_text())
    doc["config"]["model"].update(n_candidates=4, flow_steps=4)         # a checkpoint from before the policy section
    (legacy / "config.json").write_text(json.dumps(doc))
    from hapticwam.policy.replan import checkpoint_policy
    assert (checkpoint_policy(legacy).n_candidates, checkpoint_policy(legacy).flow_steps) == (4, 4)
    train_readout(legacy, dataset, tmp_path / "ro", TCFG, ReadoutConfig(hidden_pcs=2, width=32, layers=2), progress=False)
    assert (checkpoint_policy(tmp_path / "ro").n_candidates, checkpoint_policy(tmp_path / "ro").flow_steps) == (4, 4)
