import json
import os

import numpy as np
import pytest

from hapticwam.data import schema
from hapticwam.data.episode import (Episode, EpisodeError, checksum_episode, load_episode, read_meta,
                                    save_episode, validate_episode)
from hapticwam.data.synthetic import synthetic_episode


def _equal(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def test_round_trip(tmp_path, episode_pair):
    arrays, meta = episode_pair
    path = tmp_path / "ep.npz"
    checksum = save_episode(path, arrays, meta)
    ep = load_episode(path)
    assert set(ep.arrays) == set(arrays)
    for k in arrays:
        assert _equal(ep.arrays[k], arrays[k]), k
    assert ep.meta == json.loads(json.dumps(meta))
    assert ep.checksum() == checksum == checksum_episode(arrays, meta)
    assert read_meta(path) == ep.meta
    assert ep.name == "ep" and ep.duration == 8.0
    assert ep.has("tactile") and ep.has("rgb")
    assert set(ep.stream("tactile")) == {"t", "gel", "fields", "state"}
    assert ep.times("rgb").dtype == np.float64
    assert os.listdir(tmp_path) == ["ep.npz"]          # no temporary file left behind


def test_every_schema_key_and_timestamps_present(episode_pair):
    arrays, meta = episode_pair
    spec = schema.stream_spec(tuple(meta["tactile_grid"]), tuple(meta["rgb_size"]))
    assert set(arrays) == set(spec) | {f"{s}/t" for s in schema.RATES}
    for k, (shape, dtype) in spec.items():
        assert arrays[k].shape[1:] == shape and arrays[k].dtype == np.dtype(dtype), k


def test_checksum_stable_across_writes_and_sensitive_to_content(tmp_path, episode_pair):
    arrays, meta = episode_pair
    c1 = save_episode(tmp_path / "a.npz", arrays, meta)
    c2 = save_episode(tmp_path / "b.npz", arrays, meta)
    c3 = save_episode(tmp_path / "a.npz", arrays, meta)          # overwrite, later zip timestamps
    assert c1 == c2 == c3 == load_episode(tmp_path / "b.npz").checksum()
    changed = dict(arrays)
    changed["robot/q"] = arrays["robot/q"].copy()
    changed["robot/q"][10, 2] += 1e-3
    assert checksum_episode(changed, meta) != c1
    assert checksum_episode(arrays, {**meta, "seed": meta["seed"] + 1}) != c1
    retyped = {**arrays, "robot/t": arrays["robot/t"].astype(np.float32)}
    assert checksum_episode(retyped, meta) != c1
    # key order and numpy scalars in meta do not matter
    assert checksum_episode(dict(reversed(list(arrays.items()))), {**meta, "seed": np.int64(meta["seed"])}) == c1


def _drop(arrays, key):
    arrays = dict(arrays)
    del arrays[key]
    return arrays


def _set(arrays, key, fn):
    arrays = dict(arrays)
    arrays[key] = fn(arrays[key].copy())
    return arrays


def _nan_at(idx):
    def fn(a):
        a[idx] = np.nan
        return a
    return fn


def _swap_ticks(t):
    t[5], t[6] = t[6], t[5]
    return t


CORRUPTIONS = {
    "missing field": (lambda a, m: (_drop(a, "robot/qd"), m), "robot/qd", "missing"),
    "missing stream": (lambda a, m: ({k: v for k, v in a.items() if not k.startswith("tactile/")}, m),
                       "tactile/t", "missing"),
    "wrong dtype": (lambda a, m: (_set(a, "robot/q", lambda x: x.astype(np.float64)), m), "robot/q", "dtype"),
    "wrong shape": (lambda a, m: (_set(a, "tactile/state", lambda x: x[:, :, :10]), m), "tactile/state", "shape"),
    "wrong length": (lambda a, m: (_set(a, "wrench/est", lambda x: x[:-1]), m), "wrench/est", "shape"),
    "NaN outside CoP": (lambda a, m: (_set(a, "tactile/state", _nan_at((3, 1, 2))), m), "tactile/state", "NaN"),
    "NaN in robot": (lambda a, m: (_set(a, "robot/q", _nan_at((7, 0))), m), "robot/q", "NaN"),
    "NaN in fields": (lambda a, m: (_set(a, "tactile/fields", _nan_at((2, 0, 1, 0, 0))), m), "tactile/fields", "NaN"),
    "bad rate": (lambda a, m: (_set(a, "rgb/t", lambda t: t * 0.9), m), "rgb/t", "rate mismatch"),
    "non-monotonic": (lambda a, m: (_set(a, "action/t", _swap_ticks), m), "action/t", "non-monotonic"),
    "unknown schema": (lambda a, m: (a, {**m, "schema_version": 99}), "meta.schema_version", "99"),
    "missing meta key": (lambda a, m: (a, {k: v for k, v in m.items() if k != "outcome"}), "meta.outcome", "missing"),
    "bad outcome": (lambda a, m: (a, {**m, "outcome": {**m["outcome"], "level": 7}}), "meta.outcome.level", "0..3"),
    "meta rate": (lambda a, m: (a, {**m, "rates": {**m["rates"], "tactile": 30.0}}), "meta.rates.tactile", "rate"),
    "undeclared stream": (lambda a, m: (a, {**m, "streams_present": [s for s in m["streams_present"] if s != "rgb"]}),
                          "rgb/", "streams_present"),
    "unknown array": (lambda a, m: ({**a, "robot/extra": a["robot/q"]}, m), "robot/extra", "unexpected"),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_corruption_names_file_and_field(tmp_path, episode_pair, case):
    corrupt, field, words = CORRUPTIONS[case]
    arrays, meta = corrupt(*episode_pair)
    path = tmp_path / "bad.npz"
    save_episode(path, arrays, meta)
    with pytest.raises(EpisodeError) as err:
        load_episode(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg and words in msg, msg
    assert isinstance(err.value, ValueError)
    load_episode(path, validate=False)          # still readable without validation
    with pytest.raises(EpisodeError):
        validate_episode(arrays, meta, "mem")


def test_nan_cop_is_allowed_and_present_without_contact(episode_pair):
    arrays, meta = episode_pair
    state = arrays["tactile/state"]
    no_touch = arrays["tactile/fields"][:, :, 2].reshape(state.shape[0], 2, -1).max(-1) <= 0    # (T, 2)
    assert no_touch.any() and (~no_touch).any()
    np.testing.assert_array_equal(np.isnan(state[..., 7]), no_touch)
    np.testing.assert_array_equal(np.isnan(state[..., 8]), no_touch)
    validate_episode(arrays, meta, "mem")


def test_optional_stream_absent(tmp_path, episode_pair):
    arrays, meta = episode_pair
    arrays = {k: v for k, v in arrays.items() if not k.startswith(("tactile/", "rgb/"))}
    meta = {**meta, "streams_present": ["robot", "wrench", "object", "action"]}
    save_episode(tmp_path / "e.npz", arrays, meta)
    ep = load_episode(tmp_path / "e.npz")
    assert not ep.has("tactile") and not ep.has("rgb") and ep.has("robot")
    with pytest.raises(EpisodeError, match="tactile/t"):
        ep.times("tactile")


def test_unreadable_files(tmp_path):
    with pytest.raises(EpisodeError, match="does not exist"):
        load_episode(tmp_path / "nope.npz")
    bad = tmp_path / "junk.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(EpisodeError, match=f"{bad}: file"):
        load_episode(bad)
    np.savez(tmp_path / "nometa.npz", x=np.zeros(3))
    with pytest.raises(EpisodeError, match="meta: missing"):
        load_episode(tmp_path / "nometa.npz")


def test_save_refuses_meta_inside_arrays(tmp_path, episode_pair):
    arrays, meta = episode_pair
    with pytest.raises(EpisodeError, match="meta"):
        save_episode(tmp_path / "x.npz", {**arrays, "meta": np.array("{}")}, meta)
    assert os.listdir(tmp_path) == []


def test_synthetic_is_deterministic_and_plausible(make_episode):
    a1, m1 = make_episode("egg", 5)
    a2, m2 = make_episode("egg", 5)
    a3, m3 = make_episode("egg", 6)
    assert checksum_episode(a1, m1) == checksum_episode(a2, m2) != checksum_episode(a3, m3)
    tt, st = a1["tactile/t"], a1["tactile/state"]
    touching = (st[:, :, 2] >= 0.5).any(1)
    onset, release = tt[touching][0], tt[touching][-1]
    assert 2.9 < onset < 3.8 and 6.2 < release < 7.2
    assert st[:, :, 9].max() > 0.3                              # slip bursts
    assert m1["outcome"]["success"] and m1["outcome"]["level"] == 3
    obj = a1["object/pos"]
    assert obj[-1, 2] < obj[:, 2].max() - 0.05                  # lifted, then placed
    f, mf = make_episode("egg", 0, "failure")
    assert mf["failure_mode"] == "over_grasp" and mf["outcome"]["cracked"] and not mf["outcome"]["success"]
    assert mf["outcome"]["pinch_peak_n"] > m1["outcome"]["pinch_peak_n"] * 3
    _, mu = make_episode("egg", 1, "failure")
    assert mu["failure_mode"] == "under_grasp" and mu["outcome"]["level"] == 1
    rgb = a1["rgb/frames"]
    assert np.abs(rgb[-1].astype(int) - rgb[0].astype(int)).max() > 50   # the blobs moved


def test_synthetic_default_sizes_validate():
    arrays, meta = synthetic_episode()
    validate_episode(arrays, meta, "default")
    assert arrays["tactile/fields"].shape[1:] == (2, 8, 36, 48)
    assert arrays["rgb/frames"].shape[1:] == (64, 64, 3)
    assert isinstance(Episode(arrays, meta).name, str)


def test_object_array_is_named(tmp_path, episode_pair):
    arrays, meta = episode_pair
    bad = {**arrays, "robot/q": np.array([{}, 1], dtype=object)}
    np.savez(tmp_path / "obj.npz", meta=np.array(json.dumps(meta)), **bad)
    with pytest.raises(EpisodeError, match="obj.npz: robot/q: unreadable"):
        load_episode(tmp_path / "obj.npz")


# --- damaged archives: every way a file can fail to read is an EpisodeError naming file and member ---

def _damaged(kind: str, path, episode_pair, flip_member):
    arrays, meta = episode_pair
    save_episode(path, arrays, meta)
    if kind == "bit-flip in a deflated member":
        flip_member(path, "tactile/fields.npy")
        return "tactile/fields"
    if kind == "bad deflate block":
        flip_member(path, "robot/q.npy", n=1, at=0.0)
        return "robot/q"
    if kind == "bit-flip in meta":
        flip_member(path, "meta.npy", n=4)
        return "meta"
    if kind == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        return "file"
    if kind == "empty":
        path.write_bytes(b"")
        return "file"
    if kind == ".npy renamed .npz":
        with open(path, "wb") as f:
            np.save(f, arrays["robot/q"])
        return "file"
    if kind == "pickle renamed .npz":
        import pickle
        path.write_bytes(pickle.dumps({"robot/q": arrays["robot/q"]}))
        return "file"
    if kind == "meta not a JSON object":
        np.savez(path, meta=np.array("[1, 2]"), **arrays)
        return "meta"
    raise AssertionError(kind)


DAMAGE = ("bit-flip in a deflated member", "bad deflate block", "bit-flip in meta", "truncated", "empty", ".npy renamed .npz",
          "pickle renamed .npz", "meta not a JSON object")


@pytest.mark.parametrize("kind", DAMAGE)
def test_a_damaged_archive_is_an_episode_error_naming_file_and_member(tmp_path, episode_pair, flip, kind):
    path = tmp_path / "ep.npz"
    member = _damaged(kind, path, episode_pair, flip)
    with pytest.raises(EpisodeError) as err:
        load_episode(path)
    assert str(err.value).startswith(f"{path}: {member}:"), str(err.value)
    if member in ("file", "meta"):
        with pytest.raises(EpisodeError, match=f"{path}: "):
            read_meta(path)
