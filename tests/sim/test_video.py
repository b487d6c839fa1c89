"""An expert episode as an animated GIF: written, one frame per 1 / fps s, bad arguments named."""
from __future__ import annotations

import imageio.v3 as iio
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim.env import make_env
from hapticwam.sim.expert import run_expert_episode
from hapticwam.sim.video import episode_gif

STEP_S = 1.0 / schema.RATES["action"]


def test_a_short_episode_is_written_with_one_frame_per_period(tmp_path):
    g = episode_gif("waffles", 101, tmp_path / "clip.gif", fps=5, size=(32, 48), max_steps=4)
    # 4 expert steps + 3 settling steps = 0.7 s: frames at t = 0, 0.2, 0.4, 0.6
    assert g.n_steps == 7 and g.n_frames == 4
    assert g.n_frames == 1 + int(g.n_steps * STEP_S * 5 + 1e-6)
    frames = iio.imread(g.path, index=None)
    assert frames.shape == (4, 32, 48, 3)
    assert frames.std() > 0                                    # a rendered scene, not a blank image
    assert not g.outcome["success"] and not g.outcome["placed"]   # 0.7 s places nothing


def test_the_observer_sees_the_reset_and_every_step():
    env = make_env("waffles", SimConfig(render=False))
    times = []
    _, n, _ = run_expert_episode(env, 101, max_steps=2, on_step=lambda e: times.append(round(e.time, 3)))
    assert times == [round(i * STEP_S, 3) for i in range(n + 1)]


@pytest.mark.parametrize("kwargs, name", [({"task": "waffle"}, "task"), ({"fps": 0}, "fps"), ({"fps": 12}, "fps"),
                                          ({"size": (32,)}, "size"), ({"camera": "top"}, "camera"),
                                          ({"max_steps": 0}, "max_steps")])
def test_a_bad_argument_is_named(tmp_path, kwargs, name):
    args = {"task": "waffles", "seed": 101, "path": tmp_path / "x.gif", "size": (32, 32), "max_steps": 1, **kwargs}
    with pytest.raises(ValueError, match=rf"^episode_gif: {name} ") as err:
        episode_gif(**args)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "x.gif").exists()
