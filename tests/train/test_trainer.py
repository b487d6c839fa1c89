import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from hapticwam.checkpoint import CheckpointError, load_checkpoint, load_train_state
from hapticwam.train.trainer import Trainer, autocast_dtype

from tests.train.toy import TinyRegressor, make_batch


def trainer(model, out, steps=8, **kw):
    kw = {"warmup": 2, "ema_decay": 0.9, "log_every": 2, "ckpt_every": 3, "bf16": False, "progress": False,
          **kw}
    return Trainer(model, model.groups(), steps=steps, out_dir=out, kind="toy", config={"steps": steps},
                   normalizers={"x": {"mean": [0.0] * 4}}, **kw)


def read_jsonl(path):
    return [json.loads(ln) for ln in Path(path).read_text().splitlines()]


def fresh_model():
    torch.manual_seed(0)
    return TinyRegressor()


def test_fit_logs_evaluates_and_checkpoints(tmp_path):
    tr = trainer(fresh_model(), tmp_path / "run")
    seen = []
    res = tr.fit(make_batch, eval_fn=lambda m: seen.append(m is tr.ema_model) or {"score": torch.tensor(1.5)},
                 eval_every=4)
    assert res["step"] == 8 and set(res) == {"step", "metrics", "eval"}
    assert res["eval"] == {"score": 1.5} and seen == [True, True]
    lines = read_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert [ln["step"] for ln in lines] == [2, 4, 6, 8]
    for ln in lines:
        assert {"step", "lr", "lr/body", "lr/head", "loss", "mse", "pred_mean", "grad_norm", "steps_per_s",
                "time"} <= set(ln)
    assert "eval/score" in lines[1] and "eval/score" in lines[3] and "eval/score" not in lines[0]
    assert lines[0]["lr/head"] == pytest.approx(3 * lines[0]["lr/body"])
    sd, cfg, norms, meta = load_checkpoint(tmp_path / "run", expected_kind="toy")
    assert meta["extra"]["step"] == 8 and cfg == {"steps": 8} and norms == {"x": {"mean": [0.0] * 4}}
    for k, v in tr.ema_model.state_dict().items():        # the deployed weights are the EMA ones
        assert torch.equal(sd[k], v)
    assert not torch.equal(sd["head.weight"], tr.model.head.weight.detach())
    st = load_train_state(tmp_path / "run")
    assert st["step"] == 8 and st["world_size"] == 1


def test_resume_after_exception_matches_uninterrupted(tmp_path):
    full = trainer(fresh_model(), tmp_path / "full")
    full.fit(make_batch, eval_fn=lambda m: {"w": float(m.head.weight.sum())}, eval_every=4)

    def crashing(step):
        if step == 5:
            raise RuntimeError("killed")
        return make_batch(step)
    part = trainer(fresh_model(), tmp_path / "part")
    with pytest.raises(RuntimeError, match="killed"):
        part.fit(crashing, eval_fn=lambda m: {"w": float(m.head.weight.sum())}, eval_every=4)
    assert load_train_state(tmp_path / "part")["step"] == 3          # last checkpoint before the kill
    resumed = trainer(fresh_model(), tmp_path / "part")
    res = resumed.fit(make_batch, eval_fn=lambda m: {"w": float(m.head.weight.sum())}, eval_every=4,
                      resume=True)
    assert res["step"] == 8
    for (k, a), b in zip(full.ema_model.state_dict().items(), resumed.ema_model.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6), k
    for a, b in zip(full.model.parameters(), resumed.model.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
    a = read_jsonl(tmp_path / "full" / "metrics.jsonl")
    b = read_jsonl(tmp_path / "part" / "metrics.jsonl")
    assert [x["step"] for x in b] == [2, 4, 6, 8]
    for x, y in zip(a, b):
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-6) and x.get("eval/w") == pytest.approx(y.get("eval/w"))
    # resuming a finished run is a no-op that returns the final state
    again = trainer(fresh_model(), tmp_path / "part").fit(make_batch, resume=True)
    assert again["step"] == 8 and again["metrics"]["loss"] == pytest.approx(b[-1]["loss"])


KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys, torch
    torch.set_num_threads(1)
    from tests.train.toy import TinyRegressor, make_batch
    from tests.train.test_trainer import trainer
    out, kill_at, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
    torch.manual_seed(0)
    m = TinyRegressor()
    def nb(step):
        if step == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return make_batch(step)
    trainer(m, out, steps=10).fit(nb, resume=resume)
""")


def test_resume_after_sigkill(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    run = lambda out, k, r: subprocess.run([sys.executable, "-c", KILL_SCRIPT, str(out), str(k), r],  # noqa
                                           env=env, capture_output=True, text=True, timeout=120)
    p = run(tmp_path / "a", 7, "0")
    assert p.returncode == -signal.SIGKILL, p.stderr
    assert load_train_state(tmp_path / "a")["step"] == 6
    p = run(tmp_path / "a", -1, "1")
    assert p.returncode == 0, p.stderr
    ref = trainer(fresh_model(), tmp_path / "ref", steps=10)
    ref.fit(make_batch)
    got = load_checkpoint(tmp_path / "a", expected_kind="toy")[0]
    for k, v in ref.ema_model.state_dict().items():
        assert torch.allclose(got[k], v, atol=1e-6), k
    assert sorted(os.listdir(tmp_path)) == ["a", "ref"]             # no temp directories left


def test_kind_mismatch_on_resume(tmp_path):
    trainer(fresh_model(), tmp_path / "r", steps=3).fit(make_batch)
    m = fresh_model()
    t = Trainer(m, m.groups(), steps=3, warmup=1, ema_decay=0.9, out_dir=tmp_path / "r",
                kind="student", config={}, normalizers={}, bf16=False, progress=False)
    with pytest.raises(CheckpointError, match="'toy' checkpoint, but a 'student' checkpoint was expected"):
        t.fit(make_batch, resume=True)
    with pytest.raises(CheckpointError, match="planned for 3 steps"):
        trainer(fresh_model(), tmp_path / "r", steps=5).fit(make_batch, resume=True)


def test_fresh_run_discards_old_state(tmp_path):
    trainer(fresh_model(), tmp_path / "r", steps=3).fit(make_batch)
    t = trainer(fresh_model(), tmp_path / "r", steps=4, ckpt_every=10)

    def crash(step):
        if step == 1:
            raise RuntimeError("stop")
        return make_batch(step)
    with pytest.raises(RuntimeError):
        t.fit(crash)
    assert not (tmp_path / "r" / "state").exists()
    with pytest.warns(UserWarning, match="no training state"):
        trainer(fresh_model(), tmp_path / "r", steps=4).fit(make_batch, resume=True)


def test_bad_inputs_are_named(tmp_path):
    m = fresh_model()
    with pytest.raises(ValueError, match=r"trainable parameters are in no param group \(e.g. \['head.weight'"):
        Trainer(m, [m.groups()[0]], 3, 1, 0.9, tmp_path, "toy", {}, {}, bf16=False)
    with pytest.raises(ValueError, match="is frozen"):
        Trainer(m, [{"params": [m.frozen.weight], "lr": 1.0}], 3, 1, 0.9, tmp_path, "toy", {}, {})
    with pytest.raises(ValueError, match="warmup"):
        trainer(m, tmp_path, steps=3, warmup=5)

    class NaN(TinyRegressor):
        def forward(self, batch):
            return torch.tensor(float("nan"), requires_grad=True), {}
    torch.manual_seed(0)
    n = NaN()
    with pytest.raises(FloatingPointError, match="non-finite loss nan at step 0"):
        trainer(n, tmp_path / "nan").fit(make_batch)


def test_bf16_policy():
    cpu = torch.device("cpu")
    assert autocast_dtype(cpu, True) is None and autocast_dtype(cpu, False) is None
    assert autocast_dtype(cpu, "always") in (torch.bfloat16, None)
    with pytest.raises(ValueError, match="bf16 must be one of"):
        autocast_dtype(cpu, "yes")


def _interrupted_at(out, step, config):
    """A run of 8 steps killed after checkpointing step ``step`` (ckpt_every=3 -> 3 or 6)."""
    m = fresh_model()
    t = Trainer(m, m.groups(), steps=8, warmup=2, ema_decay=0.9, out_dir=out, kind="toy", config=config,
                normalizers={}, bf16=False, progress=False, log_every=1, ckpt_every=3)

    def stop(s):
        if s == step:
            raise RuntimeError("killed")
        return make_batch(s)
    with pytest.raises(RuntimeError):
        t.fit(stop)


def test_resume_refuses_another_config_profile_or_data(tmp_path):
    base = {"profile": "ci", "lr": 1e-3, "data": {"data_dir": "d", "manifests": ["aaa"]}}
    _interrupted_at(tmp_path / "r", 7, base)
    for changed, path in (({**base, "profile": "quick"}, "config.profile: stored \"ci\", now \"quick\""),
                          ({**base, "lr": 2e-3}, "config.lr"),
                          ({**base, "data": {**base["data"], "manifests": ["bbb"]}}, "config.data.manifests")):
        m = fresh_model()
        t = Trainer(m, m.groups(), steps=8, warmup=2, ema_decay=0.9, out_dir=tmp_path / "r", kind="toy",
                    config=changed, normalizers={}, bf16=False, progress=False)
        with pytest.raises(CheckpointError, match="resume refused: the saved run has another config") as e:
            t.fit(make_batch, resume=True)
        assert path in str(e.value), str(e.value)
    # a key the stored run lacks (added by newer code) is no difference: the resume goes on
    m = fresh_model()
    t = Trainer(m, m.groups(), steps=8, warmup=2, ema_decay=0.9, out_dir=tmp_path / "r", kind="toy",
                config={**base, "new_field": 1}, normalizers={}, bf16=False, progress=False)
    assert t.fit(make_batch, resume=True)["step"] == 8


def test_resume_drops_a_torn_metrics_line(tmp_path):
    out = tmp_path / "r"
    _interrupted_at(out, 7, {})
    log = out / "metrics.jsonl"
    whole = log.read_text()
    log.write_text(whole + '{"step": 7, "lr": 0.00')                   # killed while writing step 7
    m = fresh_model()
    t = Trainer(m, m.groups(), steps=8, warmup=2, ema_decay=0.9, out_dir=out, kind="toy", config={},
                normalizers={}, bf16=False, progress=False, log_every=1, ckpt_every=3)
    with pytest.warns(UserWarning, match="dropped 1 torn line"):
        t.fit(make_batch, resume=True)
    assert [r["step"] for r in read_jsonl(log)] == [1, 2, 3, 4, 5, 6, 7, 8]
