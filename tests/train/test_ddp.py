"""Two gloo ranks on the CPU under torchrun: the toy regressor (same final weights on both, files only
from rank 0) and the real tiny teacher (two ranks = one process on the same global batch)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hapticwam.train import ddp
from hapticwam.checkpoint import load_checkpoint, load_train_state

ROOT = Path(__file__).resolve().parents[2]


def test_two_gloo_ranks_agree_and_only_rank0_writes(tmp_path):
    out, rep = tmp_path / "run", tmp_path / "report"
    rep.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "tests" / "train" / "ddp_worker.py"), str(out), str(rep)]
    p = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    r0, r1 = (torch.load(rep / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert r0["world_size"] == 2 and r0["backend"] == "gloo" and r0["is_wrapped"]
    for key in ("model", "ema"):
        for k, v in r0[key].items():
            assert torch.allclose(v, r1[key][k], atol=1e-7), (key, k)
    m0, m1 = r0["result"]["metrics"], r1["result"]["metrics"]
    m0.pop("steps_per_s"), m1.pop("steps_per_s")                        # each rank times itself
    assert m0 == m1                                                     # the rest is averaged over ranks
    assert r0["result"]["eval"] == r1["result"]["eval"]
    assert json.loads((rep / "saves0.json").read_text()) == [3, 6]
    assert json.loads((rep / "saves1.json").read_text()) == []
    lines = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in lines] == [2, 3, 4, 6]                 # one line per step, not per rank
    sd, _, _, meta = load_checkpoint(out, expected_kind="toy")
    assert meta["extra"]["world_size"] == 2
    for k, v in r0["ema"].items():
        assert torch.equal(sd[k], v)
    st = load_train_state(out)
    assert len(st["rng"]) == 2 and not torch.equal(st["rng"][0]["torch"], st["rng"][1]["torch"])
    assert sorted(os.listdir(tmp_path)) == ["report", "run"]


def test_single_process_helpers(monkeypatch):
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    info = ddp.setup_distributed("cpu")
    assert (info.rank, info.world_size, info.backend, info.is_main) == (0, 1, None, True)
    m = torch.nn.Linear(2, 2)
    assert ddp.wrap(m, info) is m and ddp.unwrap(m) is m and ddp.is_main()
    assert ddp.all_gather_object({"a": 1}) == [{"a": 1}]
    a, b = ddp.step_rng(0, 5, rank=0).random(3), ddp.step_rng(0, 5, rank=1).random(3)
    assert not np.allclose(a, b) and np.allclose(a, ddp.step_rng(0, 5, rank=0).random(3))
    assert ddp.rank_seed(0, 0) != ddp.rank_seed(0, 1)
    g1, g2 = ddp.step_generator(3, 7, 0), ddp.step_generator(3, 7, 0)
    assert torch.equal(torch.randn(4, generator=g1), torch.randn(4, generator=g2))


def test_bad_environment_is_named(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(RuntimeError, match=r"WORLD_SIZE='two' is not an integer"):
        ddp.env_info()
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "3")
    with pytest.raises(RuntimeError, match=r"RANK=3, WORLD_SIZE=2"):
        ddp.env_info()
    monkeypatch.setenv("RANK", "1")
    assert ddp.env_info() == (1, 2, 0)


def _torchrun(script: str, *args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "tests" / "train" / script), *map(str, args)]
    return subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=240)


@pytest.fixture(scope="module")
def tiny_teacher_inputs(tmp_path_factory):
    """A tiny synthetic dataset and a tiny random backbone (as in test_teacher.py)."""
    from hapticwam.data.synthetic import write_synthetic_dataset
    from hapticwam.models.backbone import save_backbone
    from hapticwam.models.dit import DiT, DiTConfig
    from hapticwam.models.vae import CausalVideoVAE, VAEConfig
    root = tmp_path_factory.mktemp("ddp_teacher")
    write_synthetic_dataset(root / "data", tactile_grid=(12, 9))
    torch.manual_seed(0)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    with torch.no_grad():                        # as after pretraining: adaLN-Zero layers non-zero
        for m in [b.adaLN_modulation[-1] for b in dit.blocks] + [dit.final_layer.adaLN_modulation[-1],
                                                                  dit.final_layer.linear]:
            m.weight.normal_(0, 0.05)
            m.bias.normal_(0, 0.05)
    save_backbone(root / "backbone", CausalVideoVAE(VAEConfig(base_channels=8)), dit)
    return root / "data", root / "backbone"


def test_two_gloo_ranks_train_the_teacher_as_one_process_on_the_global_batch(tiny_teacher_inputs, tmp_path):
    """Two ranks of 2 windows each for 3 updates = one process on the same 4-window global batches
    (with each rank's noise draws: ddp_teacher_worker's docstring) -- the real teacher, its LoRA and
    new modules, through the Trainer and DDP; rank 1 starts from other weights (DDP broadcasts)."""
    from tests.train import ddp_teacher_worker as w
    data, backbone = tiny_teacher_inputs
    rep = tmp_path / "report"
    rep.mkdir()
    p = _torchrun("ddp_teacher_worker.py", data, backbone, rep)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    r0, r1 = (torch.load(rep / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert (r0["world_size"], r0["backend"], r0["step"]) == (2, "gloo", w.STEPS)
    initial, ref = w.train_reference(data, backbone, tmp_path / "reference")
    assert set(r0["weights"]) == set(r1["weights"]) == set(ref) and len(ref) > 10
    moved = max(float((ref[k] - initial[k]).abs().max()) for k in ref)
    worst = {}
    for k in ref:
        assert torch.equal(r0["weights"][k], r1["weights"][k]), f"ranks disagree on {k}"
        worst[k] = float((r0["weights"][k] - ref[k]).abs().max())
    k_max = max(worst, key=worst.get)
    # the updates are ~1e-4..1e-3 per parameter; DDP and the reference differ only in summation order
    assert moved > 1e-4 and worst[k_max] < 1e-6 + 1e-3 * moved, \
        f"DDP differs from one process on the global batch: {k_max} by {worst[k_max]:.3g} (updates up to {moved:.3g})"
