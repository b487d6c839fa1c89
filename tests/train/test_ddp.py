"""Two gloo ranks on the CPU under torchrun: same final weights on both, files only from rank 0."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from hapticwam.train import ddp
from hapticwam.train.checkpoint import load_checkpoint, load_train_state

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
    try:
        ddp.env_info()
    except RuntimeError as e:
        assert "WORLD_SIZE='two'" in str(e)
    else:
        raise AssertionError("no error")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "3")
    try:
        ddp.env_info()
    except RuntimeError as e:
        assert "RANK=3, WORLD_SIZE=2" in str(e)
