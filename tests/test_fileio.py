import json
import os
import stat

import pytest

from hapticwam import fileio


def test_writes_land_whole_with_the_usual_mode_and_no_leftovers(tmp_path):
    p = fileio.write_json(tmp_path / "sub" / "a.json", {"x": 1}, indent=1)
    assert json.loads(p.read_text()) == {"x": 1} and p.read_text().endswith("}\n")
    mask = os.umask(0o022)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    fileio.write_text(p, "new")
    assert p.read_text() == "new"
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path):
    p = fileio.write_bytes(tmp_path / "a.bin", b"old")

    def boom(f):
        f.write(b"half")
        raise OSError("disk full")
    with pytest.raises(OSError, match="disk full"):
        fileio.atomic_write(p, boom)
    assert p.read_bytes() == b"old"
    assert [x.name for x in tmp_path.iterdir()] == ["a.bin"]
    with pytest.raises(ValueError):                     # a NaN refused by json leaves nothing behind
        fileio.write_json(tmp_path / "b.json", float("nan"), allow_nan=False)
    assert not (tmp_path / "b.json").exists()
