"""A recorded trial replayed kinematically as an animated GIF: the live frames, frames that move, bad files named."""
from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data.episode import load_episode, save_episode
from hapticwam.sim.env import make_env
from hapticwam.sim.expert import run_expert_episode
from hapticwam.sim.video import episode_gif, trial_gif

SIZE = (32, 48)


@pytest.fixture(scope="module")
def short_trial(tmp_path_factory):
    """0.7 s of the expert on waffles 101 (4 steps + 3 settling), recorded and saved as an episode file."""
    env = make_env("waffles", SimConfig(render=False), record=True)
    outcome, _, _ = run_expert_episode(env, 101, max_steps=4)
    path = tmp_path_factory.mktemp("trial") / "short.npz"
    save_episode(path, env.episode_arrays(), {"task": "waffles", "seed": 101, "duration": env.time,
                                              "outcome": outcome.to_dict()})
    env.close()
    return path


def test_the_replay_draws_what_the_live_rig_drew(short_trial, tmp_path):
    g = trial_gif(short_trial, tmp_path / "trial.gif", fps=5, size=SIZE)
    assert (g.task, g.seed) == ("waffles", 101) and g.outcome["placed"] is False
    assert g.duration == pytest.approx(0.696)                 # the last 125 Hz robot sample
    assert g.n_frames == 4                                     # t = 0, 0.2, 0.4, 0.6
    frames = iio.imread(g.path, index=None).astype(int)
    assert frames.shape == (4, *SIZE, 3)
    assert np.abs(frames[-1] - frames[0]).mean() > 0.5         # the arm moved
    # the same start run live (episode_gif renders the physics as it runs): the same pictures
    live = iio.imread(episode_gif("waffles", 101, tmp_path / "live.gif", fps=5, size=SIZE, max_steps=4).path,
                      index=None).astype(int)
    assert live.shape == frames.shape
    assert max(np.abs(frames[i] - live[i]).mean() for i in range(4)) < 0.1


def _copy_without(src, dst, drop=(), meta=None):
    ep = load_episode(src, validate=False)
    save_episode(dst, {k: v for k, v in ep.arrays.items() if k not in drop}, {**ep.meta, **(meta or {})})
    return dst


@pytest.mark.parametrize("drop, meta, field", [(("robot/q",), None, "robot/q"), (("object/pos",), None, "object/pos"),
                                               ((), {"task": "waffle"}, "meta.task"),
                                               ((), {"seed": None}, "meta.seed")])
def test_a_bad_trial_is_named_with_its_field(short_trial, tmp_path, drop, meta, field):
    bad = _copy_without(short_trial, tmp_path / "bad.npz", drop, meta)
    with pytest.raises(ValueError, match=rf"^trial_gif: {bad}: {field}: ") as err:
        trial_gif(bad, tmp_path / "x.gif", size=SIZE)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "x.gif").exists()


def test_a_missing_or_unreadable_file_is_named(tmp_path):
    for bad in (tmp_path / "absent.npz", tmp_path / "junk.npz"):
        if bad.name == "junk.npz":
            bad.write_bytes(b"not a zip")
        with pytest.raises(ValueError, match=rf"^trial_gif: {bad}: file: ") as err:
            trial_gif(bad, tmp_path / "x.gif", size=SIZE)
        assert "\n" not in str(err.value)


@pytest.mark.parametrize("kwargs, name", [({"fps": 0}, "fps"), ({"fps": 30}, "fps"), ({"size": (8, 8)}, "size"),
                                          ({"camera": "top"}, "camera")])
def test_a_bad_argument_is_named(short_trial, tmp_path, kwargs, name):
    with pytest.raises(ValueError, match=rf"^trial_gif: {name} "):
        trial_gif(short_trial, tmp_path / "x.gif", **{"size": SIZE, **kwargs})
