import json
import shutil

import numpy as np
import pytest

from hapticwam.cli import main as cli_main
from hapticwam.data.episode import save_episode
from hapticwam.data.manifest import MANIFEST
from hapticwam.data.validate import validate_dataset


@pytest.fixture
def sound(tmp_path, dataset_dir):
    root = tmp_path / "ds"
    shutil.copytree(dataset_dir, root)
    return root


def _edit_manifest(root, fn):
    man = json.loads((root / MANIFEST).read_text())
    fn(man)
    (root / MANIFEST).write_text(json.dumps(man))


def test_sound_dataset(dataset_dir, capsys):
    assert validate_dataset(dataset_dir) == []
    assert cli_main(["validate", str(dataset_dir)]) == 0
    assert "OK, 12 episodes" in capsys.readouterr().out


def test_checksum_mismatch(sound, capsys):
    _edit_manifest(sound, lambda m: m["episodes"][0].update(checksum="0" * 64))
    problems = validate_dataset(sound)
    name = json.loads((sound / MANIFEST).read_text())["episodes"][0]["name"]
    assert len(problems) == 1 and f"{name}.npz: checksum" in problems[0]
    assert cli_main(["validate", str(sound)]) == 1
    assert "checksum" in capsys.readouterr().out


def test_meta_differs_from_entry(sound):
    _edit_manifest(sound, lambda m: m["episodes"][1].update(seed=999, kind="failure"))
    problems = validate_dataset(sound)
    assert any("meta.seed" in p and "999" in p for p in problems)
    assert any("meta.kind" in p for p in problems)


def test_corrupt_episode_names_file_and_field(sound, make_episode):
    name = json.loads((sound / MANIFEST).read_text())["episodes"][2]["name"]
    a, m = make_episode()
    save_episode(sound / "episodes" / f"{name}.npz", {**a, "wrench/est": a["wrench/est"].astype(np.float64)}, m)
    problems = validate_dataset(sound)
    assert len(problems) == 1
    assert f"{name}.npz" in problems[0] and "wrench/est" in problems[0] and "dtype" in problems[0]
    assert cli_main(["validate", str(sound)]) == 1


def test_missing_and_unlisted_files(sound):
    eps = sorted((sound / "episodes").iterdir())
    eps[0].unlink()
    (sound / "episodes" / "stray.npz").write_bytes(b"x")
    problems = validate_dataset(sound)
    assert any(eps[0].name in p and "does not exist" in p for p in problems)
    assert any("stray.npz: file: not listed" in p for p in problems)


def test_manifest_problems(sound, tmp_path):
    _edit_manifest(sound, lambda m: m.update(schema_version=42))
    [p] = validate_dataset(sound)
    assert MANIFEST in p and "schema_version" in p and "42" in p
    _edit_manifest(sound, lambda m: (m.update(schema_version=1), m.pop("created_by"),
                                     m["episodes"][0].update(split=None)))
    problems = validate_dataset(sound)
    assert any("created_by: missing" in p for p in problems)
    assert any("split" in p and "not finalized" in p for p in problems)
    assert cli_main(["validate", str(tmp_path / "nothing")]) == 1


def test_failure_in_validation_is_flagged(sound):
    def move(m):
        for e in m["episodes"]:
            if e["kind"] == "failure":
                e["split"] = "val"
                return
    _edit_manifest(sound, move)
    assert any("nominal episodes only" in p for p in validate_dataset(sound))


def test_every_damaged_file_is_reported_in_one_run(sound, flip, capsys):
    """A bit-flipped member, a broken deflate stream, a .npy renamed .npz and a truncated file."""
    names = [e["name"] for e in json.loads((sound / MANIFEST).read_text())["episodes"]][:4]
    paths = [sound / "episodes" / f"{n}.npz" for n in names]
    flip(paths[0], "tactile/fields.npy")
    flip(paths[1], "robot/q.npy", n=1, at=0.0)
    q = np.load(paths[2])["robot/q"]
    with open(paths[2], "wb") as f:
        np.save(f, q)
    paths[3].write_bytes(paths[3].read_bytes()[:1000])
    assert cli_main(["validate", str(sound)]) == 1
    out = sorted(capsys.readouterr().out.splitlines())
    assert len(out) == 4, out
    for path, member in sorted(zip(paths, ("tactile/fields", "robot/q", "file", "file"))):
        assert any(line.startswith(f"{path}: {member}:") for line in out), (path, out)


def test_entry_with_a_non_string_name_is_a_problem_not_a_crash(sound):
    _edit_manifest(sound, lambda m: m["episodes"][0].update(name=7, file=7))
    problems = validate_dataset(sound)
    assert any("episodes[7]: name / file: expected strings" in p for p in problems)
