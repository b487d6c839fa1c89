"""Training windows with the paper's timing (Training and Inference), as numpy arrays.

A window is one training example cut from an episode at an *anchor* time ``a``: the current and
12 future frames at 4 Hz, robot state and wrench history, the previous and the next 16-row action
chunk and, for the teacher, the tactile fields and the contact package at ``cfg.contact_offsets``
after ``a`` (keys and shapes: :func:`make_window`).  "At t" means the latest sample at or before t,
here and in :mod:`hapticwam.data.ticks`.  :class:`WindowSampler` draws anchors deterministically
per episode and decodes each episode about once per pass.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from pathlib import Path

import numpy as np

from hapticwam.configs import WindowConfig
from hapticwam.data import schema
from hapticwam.data.episode import Episode, EpisodeError, load_episode, read_meta
from hapticwam.data.events import contact_flags, events_on_grid, tick_at

_DEFORM = [schema.MECH_CHANNELS.index("deform_x"), schema.MECH_CHANNELS.index("deform_y")]
_DEPTH = schema.MECH_CHANNELS.index("depth")
_FORCE_Z = schema.MECH_CHANNELS.index("force_z")
_COP = list(schema.COP_COLUMNS)
_SLIP = schema.CONTACT_STATE.index("slip")
MIN_MARGIN_S = 0.5     # an episode must last at least horizon + this to give windows


def horizon(cfg: WindowConfig) -> float:
    """Seconds a window reaches past its anchor (3 s with the paper's timing)."""
    return max(max(cfg.contact_offsets), cfg.n_future_frames / cfg.frame_hz, cfg.n_actions / cfg.action_hz)


def frame_times(anchor: float, cfg: WindowConfig) -> np.ndarray:
    """(n_future_frames + 1,) RGB times: the current frame and the future targets."""
    return anchor + np.arange(cfg.n_future_frames + 1) / cfg.frame_hz


def action_times(anchor: float, cfg: WindowConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(prev, future)`` (n_actions,) issue times: a - 1.6 .. a - 0.1 and a + 0.0 .. a + 1.5 s.

    The future chunk is the one a policy replanning at the anchor issues; its rows reach
    their pose targets 0.1 .. 1.6 s after the anchor (the paper's action targets).  The
    previous chunk is the one executed just before the anchor.
    """
    k = np.arange(1, cfg.n_actions + 1) / cfg.action_hz
    return anchor - k[::-1], anchor + k - 1.0 / cfg.action_hz


def action_weight(meta: dict) -> float:
    """0 for deliberate failures and failed rollouts (no ground-truth action loss), else 1."""
    if meta.get("kind") == "failure":
        return 0.0
    if not meta.get("outcome", {}).get("success", False):
        return 0.0   # a failed demonstration or rollout teaches no actions
    return 1.0


def actions_at(t_a: np.ndarray, value: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(len(times), 7): the action issued at the latest action tick <= each time."""
    idx = tick_at(t_a, times)
    out = value[np.clip(idx, 0, len(t_a) - 1)].astype(np.float32)
    period = 1.0 / schema.RATES["action"]
    before = idx < 0
    after = times >= t_a[-1] + period - 1e-6
    out[before | after, :6] = 0.0                      # no motion outside the recording
    out[before, 6] = value[0, 6]
    out[after, 6] = value[-1, 6]
    return out


def make_window(ep: Episode, anchor: float, cfg: WindowConfig) -> dict:
    """The window of ``ep`` at ``anchor`` ``a``, a dict of numpy arrays.

    ``H x W`` is the RGB size, ``Hg x Wg`` the tactile grid, ``C = len(cfg.contact_offsets)``,
    ``K = cfg.wrench_history``, ``N = cfg.n_actions``; ``o_j`` the j-th contact offset:

    =================  ==========================  ===============================================
    key                shape, dtype                content
    =================  ==========================  ===============================================
    rgb                (13, H, W, 3) uint8         frames at a + k / 4 s, k = 0..12
    rgb_start          (H, W, 3) uint8             the episode's first frame (the object at rest:
                                                   what ``ModelConfig.locator_frame="start"`` reads)
    robot_state        (16,) float32               robot/state at a
    wrench_hist        (K, 6) float32              the last K controller ticks <= a, oldest first
                                                   (edge-padded at the episode start)
    prev_chunk         (N, 7) float32              actions at a - 1.6 ... a - 0.1 s (before the
                                                   start: zero deltas + the first gripper value)
    actions            (N, 7) float32              actions at a + 0.1 ... a + 1.6 s (past the end:
                                                   zero deltas + the last gripper value)
    gel                (2, Hg, Wg, 3) uint8        tactile/gel at a            (teacher only)
    fields             (2, 8, Hg, Wg) float32      tactile/fields at a         (teacher only)
    fields_prev        (2, 8, Hg, Wg) float32      the tactile tick before     (teacher only)
    contact_state      (2, 11) float32             tactile/state at a (CoP NaN without contact)
    c_event            (C,) int64                  event between a + o_{j-1} and a + o_j (o_0 = 0)
    c_dD               (C, 2, 2, Hg, Wg) float32   deform_x/y at a + o_j minus at a
    c_dFz              (C, 2, Hg, Wg) float32      force_z at a + o_j minus at a
    c_mask             (C, 2, Hg, Wg) float32      depth > 0 at a + o_j
    c_cop              (C, 2, 2) float32           CoP at a + o_j (NaN where undefined)
    c_slip             (C, 2) float32              slip score at a + o_j
    c_wrench           (C, 2, 6) float32           fingertip wrench (contact-state cols 0..5)
    c_arm_wrench       (C, 6) float32              wrench/est at a + o_j
    c_contact          () float32                  1 if in contact on any tactile tick in (a, a + o_1]
    object_pos         (3,) float32                object position at a (privileged: only the ladder's
                                                   WAM-on-state variant reads it; zeros without the stream)
    action_weight      () float32                  0 for failures and failed rollouts, else 1
    has_tactile        () float32                  1 if the episode recorded tactile (else the
    has_rgb            () float32                  tactile / rgb keys are zeros of the right shape)
    task_id            () int64                    index in schema.TASKS
    episode            str                         episode name
    anchor_t           float                       a (s)
    =================  ==========================  ===============================================
    """
    m = ep.meta
    gw, gh = m["tactile_grid"]
    rh, rw = m["rgb_size"]
    a = ep.arrays
    offs = np.asarray(cfg.contact_offsets, np.float64)
    n_c = len(offs)
    w: dict = {}
    if ep.has("rgb"):
        idx = np.maximum(tick_at(a["rgb/t"], frame_times(anchor, cfg)), 0)
        w["rgb"] = a["rgb/frames"][idx]
        w["rgb_start"] = a["rgb/frames"][0]
    else:
        w["rgb"] = np.zeros((cfg.n_future_frames + 1, rh, rw, 3), np.uint8)
        w["rgb_start"] = np.zeros((rh, rw, 3), np.uint8)

    w["robot_state"] = a["robot/state"][max(int(tick_at(a["robot/t"], anchor)), 0)].astype(np.float32)
    iw = int(tick_at(a["wrench/t"], anchor))
    hist = np.clip(np.arange(iw - cfg.wrench_history + 1, iw + 1), 0, len(a["wrench/t"]) - 1)
    w["wrench_hist"] = a["wrench/est"][hist].astype(np.float32)

    prev_t, fut_t = action_times(anchor, cfg)
    w["prev_chunk"] = actions_at(a["action/t"], a["action/value"], prev_t)
    w["actions"] = actions_at(a["action/t"], a["action/value"], fut_t)

    if ep.has("tactile"):
        tt, fields, state = a["tactile/t"], a["tactile/fields"], a["tactile/state"]
        ia = max(int(tick_at(tt, anchor)), 0)
        ij = np.maximum(tick_at(tt, anchor + offs), 0)                    # (C,)
        fa = fields[ia].astype(np.float32)                                # (2, 8, Hg, Wg)
        fj = fields[ij].astype(np.float32)                                # (C, 2, 8, Hg, Wg)
        sj = state[ij]                                                    # (C, 2, 11)
        w["gel"] = a["tactile/gel"][ia]
        w["fields"] = fa
        w["fields_prev"] = fields[max(ia - 1, 0)].astype(np.float32)
        w["contact_state"] = state[ia].astype(np.float32)
        w["c_event"] = events_on_grid(tt, state, anchor + np.concatenate([[0.0], offs]), cfg)
        w["c_dD"] = fj[:, :, _DEFORM] - fa[None, :, _DEFORM]
        w["c_dFz"] = fj[:, :, _FORCE_Z] - fa[None, :, _FORCE_Z]
        w["c_mask"] = (fj[:, :, _DEPTH] > 0).astype(np.float32)
        w["c_cop"] = sj[:, :, _COP].astype(np.float32)
        w["c_slip"] = sj[:, :, _SLIP].astype(np.float32)
        w["c_wrench"] = sj[:, :, :6].astype(np.float32)
        lo, hi = int(tick_at(tt, anchor)) + 1, int(tick_at(tt, anchor + offs[0])) + 1
        w["c_contact"] = np.float32(contact_flags(state[lo:hi], cfg).any())
    else:
        w["gel"] = np.zeros((2, gh, gw, 3), np.uint8)
        w["fields"] = np.zeros((2, schema.N_MECH, gh, gw), np.float32)
        w["fields_prev"] = np.zeros((2, schema.N_MECH, gh, gw), np.float32)
        w["contact_state"] = np.zeros((2, schema.N_CONTACT_STATE), np.float32)
        w["c_event"] = np.zeros(n_c, np.int64)
        w["c_dD"] = np.zeros((n_c, 2, 2, gh, gw), np.float32)
        w["c_dFz"] = np.zeros((n_c, 2, gh, gw), np.float32)
        w["c_mask"] = np.zeros((n_c, 2, gh, gw), np.float32)
        w["c_cop"] = np.zeros((n_c, 2, 2), np.float32)
        w["c_slip"] = np.zeros((n_c, 2), np.float32)
        w["c_wrench"] = np.zeros((n_c, 2, 6), np.float32)
        w["c_contact"] = np.float32(0.0)
    iwj = np.maximum(tick_at(a["wrench/t"], anchor + offs), 0)
    w["c_arm_wrench"] = a["wrench/est"][iwj].astype(np.float32)

    if ep.has("object"):                              # privileged: the ladder's WAM-on-state rung only
        w["object_pos"] = a["object/pos"][max(int(tick_at(a["object/t"], anchor)), 0)].astype(np.float32)
    else:
        w["object_pos"] = np.zeros(3, np.float32)
    w["action_weight"] = np.float32(action_weight(m))
    w["has_tactile"] = np.float32(ep.has("tactile"))
    w["has_rgb"] = np.float32(ep.has("rgb"))
    w["task_id"] = np.int64(schema.TASKS.index(m["task"]))
    w["episode"] = ep.name
    w["anchor_t"] = float(anchor)
    return w


def collate(windows: list[dict]) -> dict:
    """Stack windows into a batch: arrays gain a leading batch axis, strings become lists."""
    if not windows:
        raise ValueError("collate: empty list of windows")
    batch = {}
    for k, v in windows[0].items():
        vals = [w[k] for w in windows]
        if isinstance(v, str):
            batch[k] = vals
        elif isinstance(v, float):
            batch[k] = np.asarray(vals, np.float64)
        else:
            shapes = {np.shape(x) for x in vals}
            if len(shapes) > 1:
                raise ValueError(f"collate: key {k!r} has differing shapes {sorted(shapes)} across episodes "
                                 f"{sorted({w['episode'] for w in windows})} (mixed tactile grids or RGB sizes?)")
            batch[k] = np.stack(vals)
    return batch


class WindowSampler:
    """``len(sampler) = n_episodes x cfg.windows_per_episode`` windows; ``sampler[i]`` is one.

    ``episodes`` are episode file paths (decoded on demand and kept in an LRU cache of
    ``cache_size`` episodes) or :class:`Episode` objects (kept in memory).  Use
    :meth:`epoch_order` for a shuffled order that visits each cached episode's windows
    together, so a pass decodes every episode about once.
    """

    def __init__(self, episodes, cfg: WindowConfig | None = None, seed: int = 0,
                 cache_size: int = 16, validate: bool = True):
        self.cfg = cfg or WindowConfig()
        self.seed = int(seed)
        self.cache_size = max(1, int(cache_size))
        self.validate = validate
        self._sources: list = []       # path str or Episode
        self._names: list[str] = []
        self._anchors: list[np.ndarray] = []
        self._cache: OrderedDict[int, Episode] = OrderedDict()
        need = horizon(self.cfg) + MIN_MARGIN_S
        for src in episodes:
            if isinstance(src, Episode):
                meta, name, where = src.meta, src.name, src.path or src.name
            else:
                where = str(src)
                meta, name = read_meta(where), Path(where).stem
            if "duration" not in meta:
                raise EpisodeError(f"{where}: meta.duration: missing")
            if meta["duration"] < need:
                raise EpisodeError(f"{where}: meta.duration: episode {name!r} lasts {meta['duration']:.3f} s, "
                                   f"windows need at least {need:.1f} s (horizon {horizon(self.cfg):.1f} s "
                                   f"+ {MIN_MARGIN_S} s)")
            if name in self._names:
                raise EpisodeError(f"{where}: episode name {name!r} appears twice in the sampler")
            self._sources.append(src if isinstance(src, Episode) else where)
            self._names.append(name)
            self._anchors.append(self._make_anchors(name, float(meta["duration"])))
        self._index = {n: i for i, n in enumerate(self._names)}

    # --- anchors --------------------------------------------------------------------------
    def _make_anchors(self, name: str, duration: float) -> np.ndarray:
        """``cfg.windows_per_episode`` anchors, deterministic per ``(seed, name)``, on the action clock.

        Stratified uniform over ``[0, duration - horizon]`` (the longest of the video, contact and
        action spans, 3 s by default; ``cfg.anchor_tail_s`` replaces the horizon there, so anchors
        can reach the end); ``cfg.start_windows`` of them stratified over the first
        ``cfg.start_span_s`` instead.
        """
        n = self.cfg.windows_per_episode
        digest = hashlib.sha256(f"{self.seed}:{name}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        tail = horizon(self.cfg) if self.cfg.anchor_tail_s is None else float(self.cfg.anchor_tail_s)
        span = duration - tail
        k = min(int(self.cfg.start_windows), n)
        a = (np.arange(n - k) + rng.random(n - k)) / max(n - k, 1) * span   # stratified, sorted
        if k:                                                     # WindowConfig.start_windows
            s0 = min(float(self.cfg.start_span_s), max(span, 0.0))
            a = np.sort(np.concatenate([(np.arange(k) + rng.random(k)) / k * s0, a]))
        # snap to the action clock: a replan happens on an action tick
        return np.clip(np.round(a * self.cfg.action_hz) / self.cfg.action_hz, 0.0, max(span, 0.0))

    def anchors(self, name: str) -> np.ndarray:
        """(windows_per_episode,) anchor times of episode ``name``."""
        if name not in self._index:
            raise KeyError(f"no episode {name!r} in this sampler")
        return self._anchors[self._index[name]].copy()

    @property
    def episode_names(self) -> list[str]:
        return list(self._names)

    # --- access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._names) * self.cfg.windows_per_episode

    def episode(self, j: int) -> Episode:
        src = self._sources[j]
        if isinstance(src, Episode):
            return src
        if j in self._cache:
            self._cache.move_to_end(j)
            return self._cache[j]
        ep = load_episode(src, validate=self.validate)
        self._cache[j] = ep
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return ep

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(f"window index {i} out of range [0, {len(self)})")
        j, k = divmod(int(i), self.cfg.windows_per_episode)
        return make_window(self.episode(j), float(self._anchors[j][k]), self.cfg)

    def epoch_order(self, epoch: int = 0) -> np.ndarray:
        """A shuffled permutation of all window indices, grouped by blocks of ``cache_size`` episodes."""
        rng = np.random.default_rng([self.seed, int(epoch)])
        n = self.cfg.windows_per_episode
        eps = rng.permutation(len(self._names))
        blocks = []
        for b in range(0, len(eps), self.cache_size):
            idx = (eps[b:b + self.cache_size, None] * n + np.arange(n)[None]).ravel()
            blocks.append(rng.permutation(idx))
        return np.concatenate(blocks) if blocks else np.zeros(0, np.int64)

    collate = staticmethod(collate)

    def batches(self, batch_size: int, epoch: int = 0):
        """Yield collated batches over one epoch in :meth:`epoch_order` (last one may be short)."""
        order = self.epoch_order(epoch)
        for b in range(0, len(order), batch_size):
            yield collate([self[int(i)] for i in order[b:b + batch_size]])
