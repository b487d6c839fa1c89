import numpy as np
import pytest

from hapticwam.configs import WindowConfig
from hapticwam.data import schema
from hapticwam.data.episode import Episode, EpisodeError
from hapticwam.data.events import contact_at, event_between
from hapticwam.data.manifest import episode_paths
from hapticwam.data.windows import WindowSampler, collate, horizon, make_window

CFG = WindowConfig()
GH, GW, RH, RW = 9, 12, 16, 16


def expected_shapes(cfg=CFG):
    c = len(cfg.contact_offsets)
    return {
        "rgb": ((cfg.n_future_frames + 1, RH, RW, 3), np.uint8),
        "robot_state": ((16,), np.float32), "wrench_hist": ((cfg.wrench_history, 6), np.float32),
        "prev_chunk": ((16, 7), np.float32), "actions": ((16, 7), np.float32),
        "gel": ((2, GH, GW, 3), np.uint8), "fields": ((2, 8, GH, GW), np.float32),
        "fields_prev": ((2, 8, GH, GW), np.float32), "contact_state": ((2, 11), np.float32),
        "c_event": ((c,), np.int64), "c_dD": ((c, 2, 2, GH, GW), np.float32),
        "c_dFz": ((c, 2, GH, GW), np.float32), "c_mask": ((c, 2, GH, GW), np.float32),
        "c_cop": ((c, 2, 2), np.float32), "c_slip": ((c, 2), np.float32),
        "c_wrench": ((c, 2, 6), np.float32), "c_arm_wrench": ((c, 6), np.float32),
        "c_contact": ((), np.float32), "action_weight": ((), np.float32),
        "has_tactile": ((), np.float32), "has_rgb": ((), np.float32), "task_id": ((), np.int64),
        "object_pos": ((3,), np.float32), "rgb_start": ((RH, RW, 3), np.uint8),
    }


@pytest.fixture(scope="module")
def tagged(make_episode):
    """An episode whose rgb frames and actions carry their own index / timestamp."""
    a, m = make_episode("egg", 4)
    a = dict(a)
    a["rgb/frames"] = a["rgb/frames"].copy()
    a["rgb/frames"][:, 0, 0, 0] = np.arange(len(a["rgb/t"]))
    a["action/value"] = a["action/value"].copy()
    a["action/value"][:, 0] = np.arange(len(a["action/t"]))
    return Episode(a, m, "/virtual/egg-nominal-004.npz")


def test_keys_shapes_dtypes(tagged):
    w = make_window(tagged, 2.3, CFG)
    shapes = expected_shapes()
    assert set(w) == set(shapes) | {"episode", "anchor_t"}
    for k, (shape, dtype) in shapes.items():
        assert np.shape(w[k]) == shape and np.asarray(w[k]).dtype == dtype, k
    assert w["episode"] == "egg-nominal-004" and w["anchor_t"] == 2.3
    i = max(int(np.searchsorted(tagged.arrays["object/t"], 2.3, side="right")) - 1, 0)
    np.testing.assert_array_equal(w["object_pos"], tagged.arrays["object/pos"][i])
    assert w["task_id"] == schema.TASKS.index("egg") and w["action_weight"] == 1.0
    assert w["has_tactile"] == 1.0 and w["has_rgb"] == 1.0
    np.testing.assert_array_equal(w["rgb_start"], tagged.arrays["rgb/frames"][0])   # the first frame


@pytest.mark.parametrize("anchor", [0.0, 0.05, 1.234, 2.0, 4.999])
def test_timing(tagged, anchor):
    a = tagged.arrays
    w = make_window(tagged, anchor, CFG)
    # rgb frames: anchor + k / 4 within one frame period
    ft = a["rgb/t"][w["rgb"][:, 0, 0, 0].astype(int)]
    want = anchor + np.arange(13) / 4.0
    assert np.all(ft <= want + 1e-9) and np.all(want - ft < 1 / 15 + 1e-9)
    # future actions issued at anchor + 0.0 .. 1.5 s (they reach their targets 0.1 .. 1.6 s
    # after the anchor), each the latest action tick <= that time
    ai = w["actions"][:, 0].astype(int)
    at = a["action/t"][ai]
    want = anchor + np.arange(0, 16) / 10.0
    assert np.all(at <= want + 1e-9) and np.all(want - at < 0.1 + 1e-9)
    np.testing.assert_array_equal(w["actions"], a["action/value"][ai])
    # previous chunk at anchor - 1.6 .. - 0.1 s; before the episode start: zero deltas, first gripper
    want = anchor - np.arange(16, 0, -1) / 10.0
    inside = want >= -1e-9
    pt = a["action/t"][w["prev_chunk"][inside, 0].astype(int)]
    assert np.all(pt <= want[inside] + 1e-9) and np.all(want[inside] - pt < 0.1 + 1e-9)
    np.testing.assert_array_equal(w["prev_chunk"][~inside, :6], 0.0)
    np.testing.assert_array_equal(w["prev_chunk"][~inside, 6], a["action/value"][0, 6])
    # robot state and wrench history at the latest controller tick <= anchor
    i = int(np.floor(anchor * 125 + 1e-6))
    np.testing.assert_array_equal(w["robot_state"], a["robot/state"][i])
    hist = np.clip(np.arange(i - 31, i + 1), 0, None)
    np.testing.assert_array_equal(w["wrench_hist"], a["wrench/est"][hist])
    # tactile at the latest tactile tick <= anchor, targets at +1, +2, +3 s
    j = int(np.floor(anchor * 8 + 1e-6))
    np.testing.assert_array_equal(w["fields"], a["tactile/fields"][j].astype(np.float32))
    np.testing.assert_array_equal(w["fields_prev"], a["tactile/fields"][max(j - 1, 0)].astype(np.float32))
    np.testing.assert_array_equal(w["gel"], a["tactile/gel"][j])
    for c, off in enumerate(CFG.contact_offsets):
        jc = int(np.floor((anchor + off) * 8 + 1e-6))
        f, f0 = a["tactile/fields"][jc].astype(np.float32), a["tactile/fields"][j].astype(np.float32)
        np.testing.assert_array_equal(w["c_dFz"][c], f[:, 7] - f0[:, 7])
        np.testing.assert_array_equal(w["c_dD"][c], f[:, 0:2] - f0[:, 0:2])
        np.testing.assert_array_equal(w["c_mask"][c], (f[:, 2] > 0).astype(np.float32))
        np.testing.assert_array_equal(w["c_cop"][c], a["tactile/state"][jc][:, 7:9])
        np.testing.assert_array_equal(w["c_slip"][c], a["tactile/state"][jc][:, 9])
        np.testing.assert_array_equal(w["c_wrench"][c], a["tactile/state"][jc][:, :6])
        np.testing.assert_array_equal(w["c_arm_wrench"][c], a["wrench/est"][int(np.floor((anchor + off) * 125 + 1e-6))])
        prev = anchor + (CFG.contact_offsets[c - 1] if c else 0.0)
        assert w["c_event"][c] == event_between(tagged, prev, anchor + off, CFG)
    ticks = a["tactile/t"][(a["tactile/t"] > anchor + 1e-6) & (a["tactile/t"] <= anchor + 1 + 1e-6)]
    assert w["c_contact"] == float(any(contact_at(tagged, t, CFG) for t in ticks))


def test_contact_targets_cover_events(tagged):
    events = np.concatenate([make_window(tagged, t, CFG)["c_event"] for t in np.arange(0, 5.0, 0.25)])
    assert set(events.tolist()) == set(range(schema.N_EVENTS))
    w = make_window(tagged, 3.5, CFG)          # holding at +1 s
    assert w["c_contact"] == 1.0 and w["c_mask"][0].any() and np.isfinite(w["c_cop"][0]).all()
    w = make_window(tagged, 0.2, CFG)          # approach: no contact, CoP undefined
    assert w["c_contact"] == 0.0 and np.isnan(w["c_cop"][0]).all()


def test_action_weight(make_episode):
    a, m = make_episode("waffles", 0, "failure")
    assert make_window(Episode(a, m), 1.0, CFG)["action_weight"] == 0.0
    a, m = make_episode("waffles", 0)
    assert make_window(Episode(a, m), 1.0, CFG)["action_weight"] == 1.0
    failed = {**m, "source": "rollout", "outcome": {**m["outcome"], "success": False}}
    assert make_window(Episode(a, failed), 1.0, CFG)["action_weight"] == 0.0
    assert make_window(Episode(a, {**m, "source": "rollout"}), 1.0, CFG)["action_weight"] == 1.0


def test_missing_streams_give_zeros(make_episode):
    a, m = make_episode("carton", 1)
    a = {k: v for k, v in a.items() if not k.startswith(("tactile/", "rgb/"))}
    m = {**m, "streams_present": ["robot", "wrench", "object", "action"]}
    w = make_window(Episode(a, m), 2.0, CFG)
    for k, (shape, dtype) in expected_shapes().items():
        assert np.shape(w[k]) == shape and np.asarray(w[k]).dtype == dtype, k
    assert w["has_tactile"] == 0.0 and w["has_rgb"] == 0.0
    assert not w["rgb"].any() and not w["fields"].any() and not w["c_event"].any()
    assert w["c_arm_wrench"].any()             # the arm wrench does not need tactile


def test_sampler_anchors_and_access(dataset_dir):
    paths = episode_paths(dataset_dir, split="train")
    s = WindowSampler(paths, CFG, seed=3, cache_size=2)
    assert len(s) == len(paths) * CFG.windows_per_episode
    name = s.episode_names[0]
    an = s.anchors(name)
    span = 8.0 - horizon(CFG)
    assert horizon(CFG) == 3.0 and len(an) == 8
    k = np.arange(8)
    # stratified, then snapped to the 10 Hz action clock (within half an action period)
    assert np.all(an >= k / 8 * span - 0.05 - 1e-9) and np.all(an <= (k + 1) / 8 * span + 0.05 + 1e-9)
    np.testing.assert_allclose(an * 10, np.round(an * 10), atol=1e-9)
    np.testing.assert_array_equal(an, WindowSampler(paths[::-1], CFG, seed=3).anchors(name))
    assert not np.allclose(an, WindowSampler(paths, CFG, seed=4).anchors(name))
    w = s[5]
    assert w["episode"] == name and w["anchor_t"] == an[5]
    assert len(s._cache) == 1
    for i in range(0, len(s), 8):
        s[i]
    assert len(s._cache) == 2                                                        # LRU bound
    with pytest.raises(IndexError):
        s[len(s)]
    with pytest.raises(KeyError):
        s.anchors("nope")
    order = s.epoch_order(1)
    assert sorted(order.tolist()) == list(range(len(s))) and not np.array_equal(order, s.epoch_order(2))


def test_start_windows_put_that_many_anchors_in_the_first_seconds(dataset_dir):
    import dataclasses
    paths = episode_paths(dataset_dir, split="train")
    name = WindowSampler(paths, CFG, seed=3).episode_names[0]
    cfg = dataclasses.replace(CFG, start_windows=3, start_span_s=1.0)
    an = WindowSampler(paths, cfg, seed=3).anchors(name)
    base = WindowSampler(paths, CFG, seed=3).anchors(name)
    assert len(an) == 8 and np.all(np.diff(an) >= 0)
    assert (an <= 1.0 + 0.05).sum() >= 3 > (base <= 1.0 + 0.05).sum()
    with pytest.raises(ValueError, match="start_windows"):
        WindowConfig(start_windows=9)


def test_collate_and_batches(dataset_dir):
    s = WindowSampler(episode_paths(dataset_dir), CFG, seed=0)
    batch = collate([s[i] for i in (0, 9, 17)])
    for k, (shape, dtype) in expected_shapes().items():
        assert batch[k].shape == (3,) + shape and batch[k].dtype == dtype, k
    assert isinstance(batch["episode"], list) and len(batch["episode"]) == 3
    assert batch["anchor_t"].dtype == np.float64
    sizes = [len(b["episode"]) for b in s.batches(16)]
    assert sum(sizes) == len(s) and max(sizes) == 16
    with pytest.raises(ValueError, match="empty"):
        collate([])


def test_collate_names_mismatched_sizes(make_episode):
    from hapticwam.data.synthetic import synthetic_episode
    a, m = synthetic_episode("egg", 0, tactile_grid=(8, 6), rgb_size=(16, 16))
    b, n = make_episode("egg", 1)
    with pytest.raises(ValueError, match="differing shapes"):
        collate([make_window(Episode(a, m), 1.0, CFG), make_window(Episode(b, n), 1.0, CFG)])


def test_short_episode_is_refused(make_episode):
    a, m = make_episode("egg", 0, duration=3.2)
    with pytest.raises(EpisodeError, match="egg-short.*3.200 s.*3.5 s"):
        WindowSampler([Episode(a, m, "/x/egg-short.npz")], CFG)
    a, m = make_episode("egg", 0, duration=3.5)
    s = WindowSampler([Episode(a, m, "/x/egg-ok.npz")], CFG)
    assert s.anchors("egg-ok").max() <= 0.5 and s[7]["rgb"].shape[0] == 13
