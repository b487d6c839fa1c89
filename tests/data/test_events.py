import numpy as np
import pytest

from hapticwam.configs import WindowConfig
from hapticwam.data import schema
from hapticwam.data.episode import Episode, EpisodeError
from hapticwam.data.events import contact_at, event_between, event_timeline

CFG = WindowConfig(contact_force_n=0.5, slip_threshold=0.3)
EV = {name: i for i, name in enumerate(schema.EVENTS)}


def hand_built(fz, slip, finger=0):
    """A tactile-only episode at 8 Hz: ticks k / 8 s with the given fz and slip on one finger."""
    n = len(fz)
    state = np.zeros((n, 2, schema.N_CONTACT_STATE), np.float32)
    state[:, finger, 2] = fz
    state[:, finger, 9] = slip
    state[:, :, 7:9] = np.nan
    arrays = {"tactile/t": np.arange(n) / 8.0, "tactile/state": state}
    return Episode(arrays, {"streams_present": ["tactile"], "duration": (n - 1) / 8.0})


#            tick:  0    1    2    3    4    5    6    7    8    9   10   11
FZ = np.array([0.0, 0.0, 0.2, 0.5, 2.0, 3.0, 3.0, 3.0, 3.0, 1.0, 0.4, 0.0])
SLIP = np.array([0, 0, 0, 0, 0.1, 0.1, 0.9, 0.1, 0.1, 0.2, 0, 0])


@pytest.mark.parametrize("finger", [0, 1])
def test_contact_threshold_and_latest_tick(finger):
    ep = hand_built(FZ, SLIP, finger)
    assert not contact_at(ep, 2 / 8, CFG)                 # 0.2 N < 0.5 N
    assert contact_at(ep, 3 / 8, CFG)                     # exactly the threshold counts
    assert not contact_at(ep, 3 / 8 - 1e-3, CFG)          # still tick 2 just before tick 3
    assert contact_at(ep, 3 / 8 + 0.1, CFG)               # latest tick <= t is tick 3
    assert not contact_at(ep, -0.5, CFG)                  # before the first tick
    assert not contact_at(ep, 100.0, CFG)                 # last tick holds after the end


@pytest.mark.parametrize("finger", [0, 1])
def test_all_five_events(finger):
    ep = hand_built(FZ, SLIP, finger)
    t = lambda k: k / 8.0                                 # noqa: E731
    assert event_between(ep, t(0), t(2), CFG) == EV["none"]
    assert event_between(ep, t(2), t(3), CFG) == EV["onset"]
    assert event_between(ep, t(3), t(5), CFG) == EV["hold"]
    assert event_between(ep, t(5), t(7), CFG) == EV["slip"]          # tick 6 slips
    assert event_between(ep, t(6), t(8), CFG) == EV["hold"]          # (t_prev, t] excludes tick 6
    assert event_between(ep, t(8), t(11), CFG) == EV["release"]
    assert event_between(ep, t(5) + 0.01, t(6) + 0.01, CFG) == EV["slip"]
    assert event_between(ep, t(6) + 0.01, t(6) + 0.05, CFG) == EV["slip"]   # no tick inside: the tick at t


def test_threshold_config_changes_events():
    ep = hand_built(FZ, SLIP)
    strict = WindowConfig(contact_force_n=2.5, slip_threshold=0.95)
    assert event_between(ep, 3 / 8, 4 / 8, strict) == EV["none"]
    assert event_between(ep, 4 / 8, 5 / 8, strict) == EV["onset"]
    assert event_between(ep, 5 / 8, 7 / 8, strict) == EV["hold"]


def test_errors():
    ep = hand_built(FZ, SLIP)
    with pytest.raises(ValueError, match="t_prev < t"):
        event_between(ep, 1.0, 1.0, CFG)
    no_tactile = Episode({"robot/t": np.arange(3) / 125.0}, {"streams_present": ["robot"], "duration": 1.0})
    with pytest.raises(EpisodeError, match="tactile"):
        contact_at(no_tactile, 0.5, CFG)


def test_timeline_on_synthetic_episode(memory_episode):
    tl = event_timeline(memory_episode, CFG, step=0.5)
    assert len(tl["t"]) == len(tl["event"]) + 1 == 17 and tl["t"][-1] == 8.0
    names = tl["names"]
    assert set(names) == set(schema.EVENTS)
    first = names.index("onset")
    assert names[:first] == ["none"] * first and 2.5 <= tl["t"][first + 1] <= 4.0
    assert names.index("release") > names.index("slip") > first
    assert names[-1] == "none"
    np.testing.assert_array_equal(tl["contact"][1:] & ~tl["contact"][:-1],
                                  np.array(tl["event"]) == EV["onset"])
