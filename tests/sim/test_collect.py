"""`hapticwam collect` / `hapticwam validate`: determinism, resume, schema refusal, corruption.

One task (egg), one nominal + one deliberate failure (over-grasp), ci profile, one worker,
rendering on as in a real collection.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hapticwam import cli
from hapticwam.data import schema
from hapticwam.data.episode import load_episode
from hapticwam.data.manifest import DatasetError
from hapticwam.sim import collect as collect_mod

ROOT = Path(__file__).resolve().parents[2]
NOMINAL = "egg_nominal_01000"
FAILURE = "egg_failure_05000"


def collect_args(out) -> list[str]:
    return ["collect", "--task", "egg", "--nominal", "1", "--failures", "1", "--seed", "0",
            "--out", str(out), "--workers", "1", "--profile", "ci"]


def manifest(out) -> dict:
    return json.loads((Path(out) / "manifest.json").read_text())


def checksums(out) -> dict[str, str]:
    return {e["name"]: e["checksum"] for e in manifest(out)["episodes"]}


def mtimes(out) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in sorted((Path(out) / "episodes").iterdir())}


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "a"
    assert cli.main(collect_args(out)) == 0
    return out


def test_collect_writes_a_sound_labelled_dataset(first, capsys):
    m = manifest(first)
    assert m["schema_version"] == schema.SCHEMA_VERSION and m["profile"] == "ci"
    assert m["rates"] == schema.RATES
    eps = {e["name"]: e for e in m["episodes"]}
    assert sorted(eps) == [FAILURE, NOMINAL]
    nom, fail = eps[NOMINAL], eps[FAILURE]
    assert (nom["kind"], nom["failure_mode"], nom["seed"]) == ("nominal", None, 1000)
    assert (fail["kind"], fail["failure_mode"], fail["seed"]) == ("failure", "over_grasp", 5000)
    assert nom["outcome"]["success"] and nom["outcome"]["level"] == 3 and nom["outcome"]["grasp_label"] == "clean"
    assert fail["outcome"]["grasp_label"] == "over_grasp" and fail["outcome"]["cracked"]
    assert not fail["outcome"]["success"]
    assert {e["split"] for e in eps.values()} <= {"train", "val"}
    assert all(e["split"] == "train" for e in eps.values() if e["kind"] == "failure")
    ep = load_episode(first / nom["file"])
    assert ep.meta["streams_present"] == sorted(schema.RATES)
    assert ep.arrays["rgb/frames"].shape[1:] == (64, 64, 3) and ep.arrays["rgb/frames"].std() > 5
    assert ep.arrays["tactile/gel"].shape[1:] == (2, 36, 48, 3)
    assert ep.checksum() == nom["checksum"]
    capsys.readouterr()
    assert cli.main(["validate", str(first)]) == 0
    assert "OK, 2 episodes" in capsys.readouterr().out


def test_same_command_twice_gives_the_same_checksums(first, tmp_path):
    """The second run is a fresh process (no environment reused from the first)."""
    out = tmp_path / "b"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}
    p = subprocess.run([sys.executable, "-m", "hapticwam.cli", *collect_args(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert checksums(out) == checksums(first)
    for name in (NOMINAL, FAILURE):
        assert load_episode(out / "episodes" / f"{name}.npz").checksum() == checksums(first)[name]


def test_rerun_into_a_finished_dataset_rewrites_nothing(first):
    before = mtimes(first)
    entries = manifest(first)["episodes"]
    assert cli.main(collect_args(first)) == 0
    assert mtimes(first) == before
    assert manifest(first)["episodes"] == entries


def test_interrupted_collection_resumes_without_rewriting_finished_episodes(first, tmp_path, monkeypatch):
    out = tmp_path / "c"
    real = collect_mod._run_job
    calls = []

    def interrupt_on_second(job_args):
        calls.append(job_args[1].name)
        if len(calls) == 2:
            # killed half way through writing the second episode
            (out / "episodes" / f".{job_args[1].name}.npz.x1y2.tmp").write_bytes(b"partial")
            raise KeyboardInterrupt
        return real(job_args)

    monkeypatch.setattr(collect_mod, "_run_job", interrupt_on_second)
    assert cli.main(collect_args(out)) == 130                         # Ctrl-C: "hapticwam collect: interrupted"
    assert calls == [NOMINAL, FAILURE]
    m = manifest(out)
    assert [e["name"] for e in m["episodes"]] == [NOMINAL] and m["episodes"][0]["split"] is None
    done = (out / "episodes" / f"{NOMINAL}.npz").stat().st_mtime_ns

    monkeypatch.setattr(collect_mod, "_run_job", lambda job_args: calls.append(job_args[1].name) or real(job_args))
    assert cli.main(collect_args(out)) == 0
    assert calls == [NOMINAL, FAILURE, FAILURE]                      # only the missing one ran
    assert (out / "episodes" / f"{NOMINAL}.npz").stat().st_mtime_ns == done
    assert sorted(p.name for p in (out / "episodes").iterdir()) == [f"{FAILURE}.npz", f"{NOMINAL}.npz"]
    assert checksums(out) == checksums(first)
    assert cli.main(["validate", str(out)]) == 0


def test_out_dir_holding_another_schema_is_refused(tmp_path, capsys):
    out = tmp_path / "old"
    (out / "episodes").mkdir(parents=True)
    (out / "manifest.json").write_text(json.dumps({"schema_version": 999, "episodes": []}))
    with pytest.raises(DatasetError, match=r"manifest.json: dataset has schema version 999"):
        collect_mod.collect(out, ["egg"], 1, 0, cfg=cli._profile("ci"), progress=False)
    capsys.readouterr()
    assert cli.main(collect_args(out)) == 2                           # one line from the command
    assert "manifest.json: dataset has schema version 999" in capsys.readouterr().err
    assert list((out / "episodes").iterdir()) == []
    assert json.loads((out / "manifest.json").read_text())["schema_version"] == 999
    # a non-empty directory that is no dataset is refused too
    other = tmp_path / "notes"
    other.mkdir()
    (other / "readme.txt").write_text("not a dataset")
    assert cli.main(collect_args(other)) == 2
    assert "not empty and has no manifest.json" in capsys.readouterr().err


def rewrite_episode(path: Path, **changes) -> None:
    """Rewrite an episode file in place with some arrays replaced (meta kept)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def test_validate_names_the_file_and_field_of_a_corruption(first, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(first, bad)
    nom, fail = bad / "episodes" / f"{NOMINAL}.npz", bad / "episodes" / f"{FAILURE}.npz"
    with np.load(nom) as z:
        q = z["robot/q"].copy()
    q[10, 2] = np.nan
    rewrite_episode(nom, **{"robot/q": q})
    with np.load(fail) as z:                                          # valid values, changed content
        rewrite_episode(fail, **{"robot/gripper": z["robot/gripper"] + np.float32(0.001)})
    capsys.readouterr()
    assert cli.main(["validate", str(bad)]) == 1
    out = capsys.readouterr().out
    assert f"{nom}: robot/q: NaN or infinite value at index (10, 2)" in out
    assert f"{fail}: checksum: manifest says" in out
    assert "Traceback" not in out


def test_workers_1_and_2_write_byte_identical_manifests(tmp_path):
    """Episodes finish in any order on two workers; the manifest lists them in a fixed one."""
    cfg = cli._profile("ci")
    outs = {}
    for workers in (2, 1):
        outs[workers] = tmp_path / f"w{workers}"
        collect_mod.collect(outs[workers], ["egg", "carton"], 2, 1, seed=0, workers=workers, cfg=cfg,
                            command=["hapticwam", "collect"], progress=False)
    assert (outs[1] / "manifest.json").read_bytes() == (outs[2] / "manifest.json").read_bytes()
    names = [e["name"] for e in manifest(outs[1])["episodes"]]
    assert names == ["carton_nominal_01000", "carton_nominal_01001", "carton_failure_05000",
                     "egg_nominal_01000", "egg_nominal_01001", "egg_failure_05000"]
    for name in names:
        assert load_episode(outs[2] / "episodes" / f"{name}.npz").checksum() == checksums(outs[1])[name]


def test_ctrl_c_with_workers_cancels_queued_episodes_and_registers_finished_ones(tmp_path, monkeypatch):
    out = tmp_path / "interrupted"
    real = collect_mod.as_completed

    def interrupted_after_first(futs):
        for f in real(futs):
            yield f
            raise KeyboardInterrupt

    monkeypatch.setattr(collect_mod, "as_completed", interrupted_after_first)
    with pytest.raises(KeyboardInterrupt):
        collect_mod.collect(out, ["egg"], 8, 0, workers=2, cfg=cli._profile("ci"), progress=False)
    files = sorted(p.name for p in (out / "episodes").iterdir())
    registered = sorted(f"{e['name']}.npz" for e in manifest(out)["episodes"])
    assert files == registered                                        # no stray or partial file
    assert 1 <= len(files) < 8                                         # the queued episodes never ran
    for e in manifest(out)["episodes"]:
        assert load_episode(out / e["file"]).checksum() == e["checksum"]


def test_fixed_squeeze_demonstrator_grips_at_the_visible_width_and_a_resume_keeps_it(first, tmp_path, capsys):
    """`CollectConfig.fixed_squeeze_mm`: the task's nominal demonstrations close to the object's grip width
    minus the squeeze and keep it (the image-chosen grip); the deliberate failures keep their own grip; a
    resume with another squeeze is refused and a bad squeeze is a one-line error."""
    from hapticwam.data.tasks import get_task
    out = tmp_path / "fixed"
    args = collect_args(out) + ["--set", 'collect.fixed_squeeze_mm={"egg": 3}']
    assert cli.main(args) == 0
    eps = {e["name"]: e for e in manifest(out)["episodes"]}
    nom = load_episode(out / eps[NOMINAL]["file"])
    assert nom.meta["expert"]["fixed_squeeze_m"] == pytest.approx(0.003)
    goal = get_task("egg").grip_width - 0.003
    assert float(nom.arrays["action/value"][:, 6].min()) == pytest.approx(goal, abs=1e-6)
    first_nom = {e["name"]: e for e in manifest(first)["episodes"]}[NOMINAL]
    force_aware = load_episode(first / first_nom["file"]).arrays["action/value"][:, 6].min()
    assert abs(float(force_aware) - goal) > 1e-4        # the force-aware expert closed elsewhere on this seed
    assert "fixed_squeeze_m" not in load_episode(out / eps[FAILURE]["file"]).meta["expert"]
    assert eps[FAILURE]["checksum"] == checksums(first)[FAILURE]
    capsys.readouterr()
    assert cli.main(collect_args(out) + ["--set", 'collect.fixed_squeeze_mm={"egg": 4}']) == 2
    err = capsys.readouterr().err.strip()
    assert "another config" in err and "fixed_squeeze_mm" in err and len(err.splitlines()) == 1
    assert cli.main(collect_args(tmp_path / "bad") + ["--set", 'collect.fixed_squeeze_mm={"eggs": 3}']) == 2
    assert "fixed_squeeze_mm: unknown task 'eggs'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
