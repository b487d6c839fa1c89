import json

from hapticwam.bench.__main__ import main
from hapticwam.models import dit, lora

KEYS = ("teacher_ms_median", "student_ms_median", "candidates", "flow_steps", "dp_ms_median",
        "student_unmerged_lora_ms_median", "student_merge_speedup", "student_within_target",
        "student_not_slower_than_dp", "target_ms", "student_plain_ms_median", "student_fast_path_speedup")


def test_bench_replan_random_tiny_models(tmp_path):
    out = tmp_path / "replan.json"
    assert main(["replan", "--json", str(out), "--n", "10", "--warmup", "0", "--flow-steps", "1",
                 "--candidates", "2", "--threads", "1", "--checkpoints", str(tmp_path / "none")]) == 0
    r = json.loads(out.read_text())
    for k in KEYS:
        assert k in r, k
    assert (r["candidates"], r["flow_steps"], r["threads"]) == (2, 1, 1)
    assert r["models"].startswith("random")
    for k in ("teacher_ms_median", "student_ms_median", "dp_ms_median", "student_unmerged_lora_ms_median",
              "student_plain_ms_median"):
        assert r[k] > 0, k
    assert len(r["student_ms"]) == 10
    assert r["student_within_target"] == (r["student_ms_median"] <= r["target_ms"])
    assert r["student_not_slower_than_dp"] == (r["student_ms_median"] <= r["dp_ms_median"])
    assert not hasattr(lora, "MERGE_AT_INFERENCE")    # the merge is per layer (LoRALinear.merge_at_inference)
    assert not hasattr(dit, "FAST_INFERENCE")         # the fast path is per model (DiT.fast_inference)
    assert "student_compiled_ms_median" not in r      # only with --compile
