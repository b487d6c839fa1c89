import json
import os

import pytest

from hapticwam.data import schema
from hapticwam.data.episode import EpisodeError, load_episode
from hapticwam.data.manifest import (ENTRY_KEYS, MANIFEST, DatasetError, DatasetWriter, assign_splits,
                                     episode_paths, read_manifest, write_episode)

CONFIG = {"name": "ci", "collect": {"val_fraction": 0.11}}


def test_writer_layout_and_entries(tmp_path, make_episode):
    root = tmp_path / "ds"
    w = DatasetWriter(root, CONFIG, ["hapticwam", "collect", "--profile", "ci"])
    assert (root / MANIFEST).is_file() and (root / "episodes").is_dir()
    a, m = make_episode("egg", 2, "failure")
    entry = w.add("egg-failure-002", a, m)
    assert list(entry) == list(ENTRY_KEYS)
    assert entry["file"] == "episodes/egg-failure-002.npz" and entry["kind"] == "failure"
    assert entry["failure_mode"] == "over_grasp" and entry["split"] is None and entry["duration"] == 8.0
    assert entry["checksum"] == load_episode(root / entry["file"]).checksum()
    man = read_manifest(root)
    assert man["schema_version"] == schema.SCHEMA_VERSION and man["profile"] == "ci"
    assert man["created_by"] == "hapticwam collect --profile ci"
    assert man["config"] == CONFIG and man["rates"] == schema.RATES
    assert [e["name"] for e in man["episodes"]] == ["egg-failure-002"]
    assert sorted(os.listdir(root / "episodes")) == ["egg-failure-002.npz"]
    assert [p for p in os.listdir(root) if p.endswith(".tmp")] == []


def test_add_validates_before_writing(tmp_path, make_episode):
    w = DatasetWriter(tmp_path / "ds", CONFIG, "collect")
    a, m = make_episode()
    with pytest.raises(EpisodeError, match="robot/q"):
        w.add("bad", {**a, "robot/q": a["robot/q"][:, :5]}, m)
    assert os.listdir(tmp_path / "ds" / "episodes") == [] and not w.has("bad")
    with pytest.raises(DatasetError, match="name"):
        w.add("../escape", a, m)


def test_refuses_other_schema_version(tmp_path):
    root = tmp_path / "ds"
    DatasetWriter(root, CONFIG, "collect")
    man = json.loads((root / MANIFEST).read_text())
    man["schema_version"] = schema.SCHEMA_VERSION + 1
    (root / MANIFEST).write_text(json.dumps(man))
    with pytest.raises(DatasetError) as err:
        DatasetWriter(root, CONFIG, "collect")
    msg = str(err.value)
    assert str(root / MANIFEST) in msg and str(schema.SCHEMA_VERSION + 1) in msg and str(schema.SCHEMA_VERSION) in msg


def test_refuses_non_empty_dir_without_manifest(tmp_path):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter(tmp_path / "ds", CONFIG, "collect")
    DatasetWriter(tmp_path / "empty", CONFIG, "collect")       # an empty or new dir is fine


def test_resume_skips_finished_episodes(tmp_path, make_episode):
    root = tmp_path / "ds"
    eps = {f"waffles-nominal-{i:03d}": make_episode("waffles", i) for i in range(3)}
    names = list(eps)
    w1 = DatasetWriter(root, CONFIG, "collect")
    for n in names[:2]:
        w1.add(n, *eps[n])
    mtimes = {n: os.stat(root / "episodes" / f"{n}.npz").st_mtime_ns for n in names[:2]}
    # an interrupted write leaves a temporary file; the next writer removes it
    (root / "episodes" / ".waffles-nominal-002.npz.abc.tmp").write_bytes(b"partial")

    w2 = DatasetWriter(root, CONFIG, "collect --resume")
    assert [w2.has(n) for n in names] == [True, True, False]
    assert w2.has(names[0], w1.entries[0]["checksum"]) and not w2.has(names[0], "0" * 64)
    written = []
    for n in names:
        if not w2.has(n):
            written.append(n)
        w2.add(n, *eps[n])                     # identical content: left untouched
    assert written == [names[2]]
    for n in names[:2]:
        assert os.stat(root / "episodes" / f"{n}.npz").st_mtime_ns == mtimes[n]
    assert [e["name"] for e in read_manifest(root)["episodes"]] == names
    assert sorted(os.listdir(root / "episodes")) == sorted(f"{n}.npz" for n in names)
    os.unlink(root / "episodes" / f"{names[1]}.npz")
    assert not DatasetWriter(root, CONFIG, "collect").has(names[1])


def test_worker_writes_parent_registers(tmp_path, make_episode):
    root = tmp_path / "ds"
    w = DatasetWriter(root, CONFIG, "collect")
    entry = write_episode(root, "carton-nominal-000", *make_episode("carton", 0))
    assert not w.has("carton-nominal-000")
    w.register(entry)
    assert w.has("carton-nominal-000", entry["checksum"])
    with pytest.raises(DatasetError, match="does not exist"):
        w.register({**entry, "name": "ghost", "file": "episodes/ghost.npz"})
    with pytest.raises(DatasetError, match="lacks keys"):
        w.register({"name": "x"})


def test_finalize_split_nominal_only(tmp_path, make_dataset):
    root = tmp_path / "ds"
    w = make_dataset(root, nominal=3, failures=2)
    man = read_manifest(root)
    val = [e for e in man["episodes"] if e["split"] == "val"]
    assert val and all(e["kind"] == "nominal" for e in val)
    assert all(e["split"] == "train" for e in man["episodes"] if e["kind"] == "failure")
    assert {e["task"] for e in val} == set(schema.TASKS)          # >= 1 per task with >= 2 nominal
    assert all(e["split"] in ("train", "val") for e in man["episodes"])
    w.finalize()
    assert read_manifest(root) == man                             # deterministic
    assert len(episode_paths(root, split="val")) == len(val)
    assert len(episode_paths(root, split="train")) == len(man["episodes"]) - len(val)
    assert len(episode_paths(root, task="egg", kind="failure")) == 2
    assert all(os.path.isabs(p) and os.path.isfile(p) for p in episode_paths(root))


def test_split_before_finalize_is_an_error(tmp_path, make_episode):
    w = DatasetWriter(tmp_path / "ds", CONFIG, "collect")
    w.add("egg-nominal-000", *make_episode("egg", 0))
    assert len(episode_paths(tmp_path / "ds")) == 1
    with pytest.raises(DatasetError, match="unassigned"):
        episode_paths(tmp_path / "ds", split="train")


def _entries(nominal, failures, tasks=schema.TASKS):
    out = []
    for t in tasks:
        out += [{"name": f"{t}-n{i}", "task": t, "seed": i, "kind": "nominal"} for i in range(nominal)]
        out += [{"name": f"{t}-f{i}", "task": t, "seed": nominal + i, "kind": "failure"} for i in range(failures)]
    return out


def test_assign_splits_reproduces_paper_counts():
    entries = _entries(250, 35)
    split = assign_splits(entries, 0.11)
    n_val = sum(s == "val" for s in split.values())
    assert (len(split) - n_val, n_val) == (761, 94)
    kinds = {e["name"]: e["kind"] for e in entries}
    assert all(kinds[n] == "nominal" for n, s in split.items() if s == "val")
    per_task = [sum(split[e["name"]] == "val" for e in entries if e["task"] == t) for t in schema.TASKS]
    assert sorted(per_task) == [31, 31, 32]
    shuffled = assign_splits(entries[::-1], 0.11)                 # independent of entry order
    assert shuffled == split


def test_assign_splits_small_cases():
    assert set(assign_splits(_entries(1, 1), 0.11).values()) == {"train"}          # a lone nominal stays train
    small = assign_splits(_entries(2, 1), 0.11)
    assert sum(s == "val" for s in small.values()) == 3                             # one per task
    assert set(assign_splits(_entries(5, 1), 0.0).values()) == {"train"}
    with pytest.raises(DatasetError):
        assign_splits(_entries(2, 1), 1.0)


def test_manifest_order_is_fixed_whatever_the_registration_order(tmp_path, make_episode):
    names = {("egg", 1, "failure"): "egg-f-1", ("waffles", 2, "nominal"): "waffles-n-2",
             ("egg", 0, "nominal"): "egg-n-0", ("waffles", 1, "nominal"): "waffles-n-1",
             ("carton", 0, "failure"): "carton-f-0"}
    entries = {k: write_episode(tmp_path / "src", n, *make_episode(*k)) for k, n in names.items()}
    manifests = []
    for order in (list(entries), list(entries)[::-1], sorted(entries, key=str)):
        root = tmp_path / f"ds{len(manifests)}"
        w = DatasetWriter(root, CONFIG, "collect")
        for k in order:
            (root / "episodes" / f"{names[k]}.npz").write_bytes((tmp_path / "src" / entries[k]["file"]).read_bytes())
            w.register(entries[k])
        w.finalize()
        manifests.append((root / MANIFEST).read_bytes())
    assert manifests[0] == manifests[1] == manifests[2]
    listed = [e["name"] for e in json.loads(manifests[0])["episodes"]]
    assert listed == ["waffles-n-1", "waffles-n-2", "carton-f-0", "egg-n-0", "egg-f-1"]   # task, kind, seed


def test_resume_refuses_another_profile_or_config_and_keeps_the_stored_one(tmp_path, make_episode):
    root = tmp_path / "ds"
    w = DatasetWriter(root, CONFIG, "collect", profile="ci")
    w.add("egg-n-0", *make_episode("egg", 0))
    with pytest.raises(DatasetError, match="profile: the dataset was written with profile 'ci', this run uses 'quick'"):
        DatasetWriter(root, CONFIG, "collect", profile="quick")
    with pytest.raises(DatasetError, match=r"another config \(config.collect.val_fraction: stored 0.11, now 0.2\)"):
        DatasetWriter(root, {**CONFIG, "collect": {"val_fraction": 0.2}}, "collect", profile="ci")
    with pytest.raises(DatasetError, match=r"config.sim \(stored run lacks it\)"):
        DatasetWriter(root, {**CONFIG, "sim": {}}, "collect", profile="ci")
    assert read_manifest(root)["config"] == CONFIG                    # never overwritten
    assert DatasetWriter(root, CONFIG, "collect", profile="ci").has("egg-n-0")


def test_a_dataset_collected_before_sim_physics_existed_resumes_as_uniform_only(tmp_path, make_episode):
    root = tmp_path / "ds"
    old = {**CONFIG, "sim": {"render": True}}                       # recorded before SimConfig.physics
    DatasetWriter(root, old, "collect", profile="ci").add("egg-n-0", *make_episode("egg", 0))
    assert DatasetWriter(root, {**CONFIG, "sim": {"render": True, "physics": "uniform"}}, "collect", profile="ci").has("egg-n-0")
    with pytest.raises(DatasetError, match=r"config.sim.physics: stored \"uniform\", now \"touch\""):
        DatasetWriter(root, {**CONFIG, "sim": {"render": True, "physics": "touch"}}, "collect", profile="ci")
    assert read_manifest(root)["config"]["sim"].get("physics", "uniform") == "uniform"     # never rewritten to touch


def test_manifest_fingerprint_follows_content_not_order(tmp_path, make_dataset):
    from hapticwam.data.manifest import manifest_fingerprint
    root = tmp_path / "ds"
    make_dataset(root, tasks=("egg",), nominal=2, failures=0)
    fp = manifest_fingerprint(root)
    man = json.loads((root / MANIFEST).read_text())
    man["episodes"].reverse()
    (root / MANIFEST).write_text(json.dumps(man))
    assert manifest_fingerprint(root) == fp
    man["episodes"][0]["checksum"] = "0" * 64
    (root / MANIFEST).write_text(json.dumps(man))
    assert manifest_fingerprint(root) != fp


def test_the_shipped_sample_manifest_is_in_the_fixed_order():
    import json
    from pathlib import Path
    from hapticwam.data.manifest import entry_order
    m = json.loads((Path(__file__).resolve().parents[2] / "data_samples" / "dataset" / "manifest.json").read_text())
    assert m["episodes"] == sorted(m["episodes"], key=entry_order)
