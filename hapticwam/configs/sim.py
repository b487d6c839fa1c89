"""The simulated rig, the demonstration counts and the training windows' timing (paper, Experimental Setup)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from hapticwam.configs.checks import check as _check
from hapticwam.data import schema
from hapticwam.data.tasks import PHYSICS


@dataclass(frozen=True)
class SimConfig:
    """Simulated rig: rates, sensor resolution, noise, safety guard."""
    tactile_grid: tuple[int, int] = (48, 36)   # (W, H) taxels per fingertip
    rgb_size: tuple[int, int] = (64, 64)       # (H, W) of the static scene camera
    render: bool = True                        # render RGB + gel images (False: physics/tactile only)
    episode_seconds: float = 14.0              # hard cap on an episode
    wrench_noise_std: float = 0.02             # relative noise on the "motor current" effort signal
    wrench_filter_hz: float = 8.0              # first-order low-pass cutoff of the wrench estimate
    guard_force_n: float = 60.0                # tactile safety guard: pinch force cutoff
    guard_action: str = "open"                 # "open" the gripper or "halt" the arm when tripped
    gripper_force_limit_n: float = 80.0        # actuator force range of the gripper
    tactile_noise_std: float = 0.03            # relative noise of the per-taxel (uncalibrated) force field
    tactile_bias: float = 0.05                 # multiplicative gain error of the per-taxel force field
    # how each seed's hidden physics is drawn: "uniform" (the tasks' hidden_ranges, independent) or
    # "touch" (the tasks' TouchRanges: a grip the image cannot choose; issue 16)
    physics: str = "uniform"

    def __post_init__(self):
        _check(tuple(self.tactile_grid) in [tuple(g) for g in schema.TACTILE_GRIDS.values()]
               or (self.tactile_grid[0] >= 4 and self.tactile_grid[1] >= 3),
               f"SimConfig.tactile_grid must be (W, H) with W >= 4, H >= 3, got {self.tactile_grid}")
        _check(self.rgb_size[0] % 8 == 0 and self.rgb_size[1] % 8 == 0,
               f"SimConfig.rgb_size must be multiples of 8 (VAE downsampling), got {self.rgb_size}")
        _check(self.guard_action in ("open", "halt"),
               f"SimConfig.guard_action must be 'open' or 'halt', got {self.guard_action!r}")
        _check(self.physics in PHYSICS, f"SimConfig.physics must be one of {PHYSICS}, got {self.physics!r}")
        _check(self.episode_seconds > 1.0, f"SimConfig.episode_seconds must be > 1, got {self.episode_seconds}")


# settings a recorded config may lack (written before the field existed), and what such a config meant
RECORDED_DEFAULTS = {"sim": {"physics": "uniform"}, "collect": {"fixed_squeeze_mm": {}}}


def with_recorded_defaults(config: dict) -> dict:
    """A recorded config dict (a manifest's, a run's ``resolved_config.json``) with the settings it
    predates filled in as they were then (:data:`RECORDED_DEFAULTS`): a dataset collected before
    ``SimConfig.physics`` existed is a ``"uniform"`` one, not one that matches any physics."""
    out = dict(config or {})
    for section, fields in RECORDED_DEFAULTS.items():
        if isinstance(out.get(section), dict):
            out[section] = {**fields, **out[section]}
    return out


@dataclass(frozen=True)
class CollectConfig:
    """Demonstration counts per task and the validation split."""
    nominal: int = 250
    failures: int = 35
    seed: int = 0                 # base seed; episode i of a task uses seed + i
    workers: int = 1
    val_fraction: float = 0.11    # of nominal episodes (paper: 94 of 855 episodes)
    # per task, a nominal demonstrator whose grip is chosen from the image alone (beyond the paper):
    # it closes to the object's visible width minus this squeeze (mm) and keeps that aperture instead
    # of closing on the pinch to a force set by the hidden physics (`hapticwam study touch` tunes the
    # squeeze on calibration seeds).  A policy that cannot sense the hidden physics can imitate this
    # grip; the force-aware one it can only average.  Empty: the force-aware expert for every task
    fixed_squeeze_mm: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self):
        _check(self.nominal >= 0 and self.failures >= 0, "CollectConfig counts must be >= 0")
        for task, mm in dict(self.fixed_squeeze_mm).items():
            _check(task in schema.TASKS, f"CollectConfig.fixed_squeeze_mm: unknown task {task!r}; expected some of {schema.TASKS}")
            _check(isinstance(mm, (int, float)) and not isinstance(mm, bool) and 0.0 < float(mm) < 40.0,
                   f"CollectConfig.fixed_squeeze_mm[{task!r}]: expected a squeeze in mm in (0, 40), got {mm!r}")
        _check(0.0 <= self.val_fraction < 1.0, f"CollectConfig.val_fraction must be in [0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class WindowConfig:
    """Training-window timing (paper, Training and Inference) and event thresholds."""
    n_future_frames: int = 12          # future RGB targets
    frame_hz: float = 4.0              # 12 frames at 4 Hz = 3 s
    contact_offsets: tuple[float, ...] = (1.0, 2.0, 3.0)   # contact targets after the anchor (s)
    n_actions: int = 16                # action targets at 0.1 .. 1.6 s
    action_hz: float = 10.0
    wrench_history: int = 32           # last k controller ticks (0.256 s at 125 Hz)
    contact_force_n: float = 0.5       # resultant normal force above which a finger is in contact
    slip_threshold: float = 0.3        # slip score above which a held contact is "slip"
    windows_per_episode: int = 8       # paper: eight windows per episode
    # anchors lie in [0, duration - anchor_tail_s]; None: duration - horizon (3 s), which leaves
    # the last 3 s of every demonstration (lowering, release, retreat) without a single anchor.
    # Targets past the end are padded (last frame / tactile tick, zero deltas, last aperture).
    anchor_tail_s: float | None = None
    # of the windows_per_episode anchors, this many lie in the first start_span_s seconds (the
    # rest over the whole span as before): the first chunks, the only windows where the arm's
    # pose and previous chunk do not already tell where the object is (beyond the paper; 0: off)
    start_windows: int = 0
    start_span_s: float = 1.5

    def __post_init__(self):
        _check(0 <= self.start_windows <= self.windows_per_episode,
               f"WindowConfig.start_windows must be in 0..windows_per_episode ({self.windows_per_episode}), "
               f"got {self.start_windows}")
        _check(self.start_span_s > 0, f"WindowConfig.start_span_s must be > 0, got {self.start_span_s}")
        _check(self.n_future_frames % 4 == 0, "WindowConfig.n_future_frames must be a multiple of 4 (VAE temporal groups)")
        _check(len(self.contact_offsets) >= 1, "WindowConfig.contact_offsets must not be empty")
        _check(self.wrench_history >= 1, "WindowConfig.wrench_history must be >= 1")

