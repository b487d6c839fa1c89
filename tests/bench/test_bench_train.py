import json
import os
import subprocess
import sys
from pathlib import Path

from hapticwam.bench.__main__ import build_parser, main

ROOT = Path(__file__).resolve().parents[2]
KEYS = ("updates_per_s", "peak_rss_mb", "params_trainable", "params_total", "threads", "size", "batch", "tokens")


def _check(r):
    for k in KEYS:
        assert k in r, k
    for k in ("updates_per_s", "peak_rss_mb", "params_trainable", "params_total", "threads", "batch"):
        assert r[k] > 0, k
    assert r["params_trainable"] < r["params_total"]
    assert (r["size"], r["batch"], r["tokens"], r["threads"]) == ("tiny", 8, 224, 1)


def test_bench_train_cli(tmp_path):
    out = tmp_path / "bench.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "hapticwam.bench", "train", "--json", str(out), "--steps", "2",
                        "--warmup", "0", "--threads", "1"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(out.read_text())
    _check(r)
    assert r["model"] in ("wam_teacher", "dit_lora")
    assert json.loads(p.stdout) == r


def test_bench_train_dit_lora(tmp_path):
    out = tmp_path / "b.json"
    assert main(["train", "--model", "dit_lora", "--steps", "1", "--warmup", "0", "--threads", "1",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    _check(r)
    assert r["model"] == "dit_lora" and r["params_trainable"] == 282624      # rank-16 LoRA on the tiny DiT


def test_dispatcher_lists_train():
    args = build_parser().parse_args(["train", "--steps", "3"])
    assert args.command == "train" and args.steps == 3 and args.json is None
