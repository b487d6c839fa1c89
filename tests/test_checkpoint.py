import json
import os
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch import nn

from hapticwam import checkpoint as ck
from hapticwam.checkpoint import (CheckpointError, has_train_state, load_checkpoint, load_into,
                                        load_train_state, save_checkpoint)


@dataclass(frozen=True)
class Cfg:
    width: int = 8
    hw: tuple = (8, 8)


class Tied(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = nn.Linear(3, 3)
        self.b = nn.Linear(3, 3)
        self.b.weight = self.a.weight                          # shared storage
        self.register_buffer("t", torch.arange(12.0).view(3, 4).t())   # non-contiguous


def test_round_trip(tmp_path):
    torch.manual_seed(0)
    m = Tied()
    norms = {"actions": {"mean": np.arange(3, dtype=np.float32), "std": torch.ones(3)}}
    save_checkpoint(tmp_path / "ck", m, "teacher", {"model": Cfg(), "lr": 1e-4}, norms, extra={"step": 7})
    sd, cfg, nz, meta = load_checkpoint(tmp_path / "ck", expected_kind="teacher")
    assert set(sd) == set(m.state_dict())
    for k, v in m.state_dict().items():
        assert torch.equal(sd[k], v) and sd[k].is_contiguous()
    assert cfg == {"model": {"width": 8, "hw": [8, 8]}, "lr": 1e-4}
    assert nz == {"actions": {"mean": [0.0, 1.0, 2.0], "std": [1.0, 1.0, 1.0]}}
    assert meta["kind"] == "teacher" and meta["extra"] == {"step": 7} and meta["schema_version"] == 1
    assert meta["has_train_state"] is False
    doc = json.loads((tmp_path / "ck" / "config.json").read_text())
    assert sorted(doc) == sorted(["kind", "schema_version", "config", "extra", "created"])
    mask = os.umask(0o022)
    os.umask(mask)
    assert (tmp_path / "ck").stat().st_mode & 0o777 == 0o777 & ~mask
    assert (tmp_path / "ck" / "weights.safetensors").stat().st_mode & 0o777 == 0o666 & ~mask
    m2 = Tied()
    load_into(m2, sd)
    assert torch.equal(m2.a.weight, m.a.weight)


def test_wrong_kind_names_both(tmp_path):
    save_checkpoint(tmp_path / "t", nn.Linear(2, 2), "teacher", {}, {})
    with pytest.raises(CheckpointError, match=r"'teacher' checkpoint, but a 'student' checkpoint was expected"):
        load_checkpoint(tmp_path / "t", expected_kind="student")
    load_checkpoint(tmp_path / "t", expected_kind=("student", "teacher"))


def test_missing_files_and_schema(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint directory"):
        load_checkpoint(tmp_path / "nope")
    d = tmp_path / "c"
    save_checkpoint(d, nn.Linear(2, 2), "vae", {}, {})
    (d / "weights.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"weights.safetensors: missing weights"):
        load_checkpoint(d)
    save_checkpoint(d, nn.Linear(2, 2), "vae", {}, {})
    doc = json.loads((d / "config.json").read_text())
    doc["schema_version"] = 99
    (d / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="unknown checkpoint schema version 99"):
        load_checkpoint(d)
    save_checkpoint(d, nn.Linear(2, 2), "vae", {}, {})
    (d / "normalizers.json").unlink()
    with pytest.raises(CheckpointError, match="missing normalizers"):
        load_checkpoint(d)
    with pytest.raises(CheckpointError, match="missing training state"):
        load_train_state(d)


def test_load_into_names_mismatch(tmp_path):
    save_checkpoint(tmp_path / "c", nn.Linear(2, 3), "x", {}, {})
    sd = load_checkpoint(tmp_path / "c")[0]
    with pytest.raises(CheckpointError, match=r"shape mismatch weight: checkpoint \(3, 2\) vs model \(4, 2\)"):
        load_into(nn.Linear(2, 4), sd)


def test_unserialisable_config_is_named(tmp_path):
    with pytest.raises(CheckpointError, match=r"config.opt: value of type object"):
        save_checkpoint(tmp_path / "c", nn.Linear(2, 2), "x", {"opt": object()}, {})
    assert not (tmp_path / "c").exists()
    assert not [p for p in tmp_path.iterdir()]                  # no temp dir left behind


def test_overwrite_keeps_foreign_files_and_state(tmp_path):
    d = tmp_path / "c"
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 1}, {}, train_state={"step": 3, "w": torch.ones(2)})
    (d / "metrics.jsonl").write_text('{"step": 1}\n')
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 2}, {})        # no new training state: the old one stays
    assert (d / "metrics.jsonl").read_text() == '{"step": 1}\n'
    assert has_train_state(d) and load_train_state(d)["step"] == 3
    assert load_checkpoint(d)[1] == {"v": 2}
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 3}, {}, train_state={"step": 9})
    assert load_train_state(d, expected_kind="x")["step"] == 9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]


def test_failed_write_leaves_old_checkpoint_intact(tmp_path, monkeypatch):
    d = tmp_path / "c"
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 1}, {})
    before = (d / "weights.safetensors").read_bytes()

    def boom(path, obj):
        raise OSError("disk full")
    monkeypatch.setattr(ck, "_write_json", boom)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 2}, {})
    assert (d / "weights.safetensors").read_bytes() == before
    assert load_checkpoint(d)[1] == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]


def test_fallback_swap_without_renameat2(tmp_path, monkeypatch):
    monkeypatch.setattr(ck, "_exchange", lambda a, b: False)
    d = tmp_path / "c"
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 1}, {})
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 2}, {})
    assert load_checkpoint(d)[1] == {"v": 2}
    assert sorted(os.listdir(tmp_path)) == ["c"]


def test_the_next_save_removes_temporaries_a_killed_save_left(tmp_path):
    d = tmp_path / "c"
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 1}, {})
    for name in (".c.tmp-abc123", ".c.tmp-zz"):                       # SIGKILL during two saves
        (tmp_path / name).mkdir()
        (tmp_path / name / "weights.safetensors").write_bytes(b"half")
    (tmp_path / ".c.old-keep").mkdir()                               # may hold the previous checkpoint
    (tmp_path / ".other.tmp-1").mkdir()                              # another checkpoint's: not ours
    save_checkpoint(d, nn.Linear(2, 2), "x", {"v": 2}, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == [".c.old-keep", ".other.tmp-1", "c"]
    assert load_checkpoint(d)[1] == {"v": 2}
