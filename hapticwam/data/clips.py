"""RGB clips and gel images for backbone pretraining (the VAE and the video world model).

A *clip* is the current RGB frame and 12 future frames at 4 Hz (paper, Training and Inference),
``(13, H, W, 3)`` uint8, taken at an anchor ``a``: frame k is the latest recorded frame at or
before ``a + k / 4`` s, with ``a`` in ``[0, duration - 3 s]``.  A *gel image* is one fingertip's
``tactile/gel`` image at one tactile tick, ``(H, W, 3)`` uint8.  Both are resized (bilinear,
antialiased) to ``size`` = the VAE's 64 x 64 input when the dataset was recorded at another size.

Draws are deterministic: :meth:`ClipSource.sample_clips` / :meth:`ClipSource.sample_gel` take a
``numpy.random.Generator`` (the training loop passes one seeded by ``(seed, rank, step)``), and
:meth:`ClipSource.fixed_clips` / :meth:`ClipSource.fixed_gel` give a fixed evaluation set
(stratified anchors, spread over episodes).  Episodes are decoded on demand and only their
RGB and gel arrays are kept, in an LRU cache of ``cache_size`` episodes.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as Fn

from hapticwam.data import schema
from hapticwam.data.episode import EpisodeError, load_episode, read_meta
from hapticwam.data.events import tick_at

CLIP_FRAMES = 13          # current frame + 12 future targets
CLIP_HZ = 4.0
CLIP_SIZE = (64, 64)      # (H, W) the VAE encodes


def resize_images(x: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(..., h, w, 3) uint8 -> (..., H, W, 3) uint8 (bilinear, antialiased); a no-op at ``size``."""
    if tuple(x.shape[-3:-1]) == tuple(size):
        return x
    lead = x.shape[:-3]
    t = torch.from_numpy(np.ascontiguousarray(x.reshape(-1, *x.shape[-3:]))).permute(0, 3, 1, 2).float()
    t = Fn.interpolate(t, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    out = t.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return out.reshape(*lead, *size, 3)


def to_unit_range(x: torch.Tensor) -> torch.Tensor:
    """uint8 images (..., H, W, 3) -> float (..., 3, H, W) in [-1, 1] (what the VAE takes)."""
    return x.movedim(-1, -3).float() / 127.5 - 1.0


class ClipSource:
    """Clips and gel images of a list of episode files (e.g. one split of a dataset)."""

    def __init__(self, paths, n_frames: int = CLIP_FRAMES, frame_hz: float = CLIP_HZ,
                 size: tuple[int, int] = CLIP_SIZE, cache_size: int = 256, validate: bool = True):
        self.n_frames, self.frame_hz, self.size = int(n_frames), float(frame_hz), tuple(size)
        self.span = (self.n_frames - 1) / self.frame_hz
        self.cache_size, self.validate = max(1, int(cache_size)), validate
        self.paths: list[str] = []
        self.metas: list[dict] = []
        for p in map(str, paths):
            meta = read_meta(p)
            for k in ("duration", "streams_present", "task"):
                if k not in meta:
                    raise EpisodeError(f"{p}: meta.{k}: missing")
            self.paths.append(p)
            self.metas.append(meta)
        streams = [set(m["streams_present"]) for m in self.metas]
        self.clip_episodes = [i for i, m in enumerate(self.metas)
                              if "rgb" in streams[i] and float(m["duration"]) >= self.span]
        self.gel_episodes = [i for i, s in enumerate(streams) if "tactile" in s]
        self._cache: OrderedDict[int, dict] = OrderedDict()

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def has_clips(self) -> bool:
        return bool(self.clip_episodes)

    @property
    def has_gel(self) -> bool:
        return bool(self.gel_episodes)

    def text(self, i: int) -> str:
        m = self.metas[i]
        return str(m.get("text") or schema.TASK_TEXT[m["task"]])

    # --- decoding ---------------------------------------------------------------------
    def _arrays(self, i: int) -> dict:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        ep = load_episode(self.paths[i], validate=self.validate)
        keep = {}
        if ep.has("rgb"):
            keep["rgb_t"], keep["rgb"] = ep.arrays["rgb/t"], ep.arrays["rgb/frames"]
        if ep.has("tactile"):
            keep["gel_t"], keep["gel"] = ep.arrays["tactile/t"], ep.arrays["tactile/gel"]
        self._cache[i] = keep
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return keep

    def clip(self, i: int, anchor: float) -> np.ndarray:
        """(n_frames, H, W, 3) uint8 clip of episode ``i`` at ``anchor`` seconds."""
        a = self._arrays(i)
        if "rgb" not in a:
            raise EpisodeError(f"{self.paths[i]}: rgb: stream not recorded, no clip can be drawn")
        times = anchor + np.arange(self.n_frames) / self.frame_hz
        idx = np.maximum(tick_at(a["rgb_t"], times), 0)
        return resize_images(a["rgb"][idx], self.size)

    def gel_image(self, i: int, tick: int, finger: int) -> np.ndarray:
        """(H, W, 3) uint8 gel image of episode ``i``, tactile tick ``tick``, finger 0 / 1."""
        a = self._arrays(i)
        if "gel" not in a:
            raise EpisodeError(f"{self.paths[i]}: tactile/gel: stream not recorded")
        return resize_images(a["gel"][tick, finger], self.size)

    def _max_anchor(self, i: int) -> float:
        return max(0.0, float(self.metas[i]["duration"]) - self.span)

    def _need(self, what: str, episodes: list[int]) -> None:
        if not episodes:
            where = Path(self.paths[0]).parent if self.paths else "<no episodes>"
            need = "an rgb stream and >= %.1f s" % self.span if what == "clips" else "a tactile stream"
            raise EpisodeError(f"{where}: no episode with {need} among {len(self.paths)} episodes; "
                               f"cannot draw {what}")

    # --- random draws -------------------------------------------------------------------
    def sample_clips(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, list[str]]:
        """``(clips (n, n_frames, H, W, 3) uint8, texts)``: uniform episode, uniform anchor."""
        self._need("clips", self.clip_episodes)
        eps = rng.choice(self.clip_episodes, size=n)
        anchors = rng.random(n)
        clips = [self.clip(int(i), float(u) * self._max_anchor(int(i))) for i, u in zip(eps, anchors)]
        return np.stack(clips), [self.text(int(i)) for i in eps]

    def sample_gel(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, H, W, 3) uint8 gel images: uniform episode, tactile tick and finger."""
        self._need("gel images", self.gel_episodes)
        out = []
        for i in rng.choice(self.gel_episodes, size=n):
            n_ticks = len(self._arrays(int(i))["gel_t"])
            out.append(self.gel_image(int(i), int(rng.integers(n_ticks)), int(rng.integers(schema.N_FINGERS))))
        return np.stack(out)

    # --- fixed evaluation sets ------------------------------------------------------------
    def fixed_clips(self, n: int) -> tuple[np.ndarray, list[str]]:
        """``n`` clips cycling through the episodes with stratified anchors (deterministic)."""
        self._need("clips", self.clip_episodes)
        E = len(self.clip_episodes)
        clips, texts = [], []
        for k in range(n):
            i = self.clip_episodes[k % E]
            rnd, per = k // E, -(-n // E)
            clips.append(self.clip(i, (rnd + 0.5) / per * self._max_anchor(i)))
            texts.append(self.text(i))
        return np.stack(clips), texts

    def fixed_gel(self, n: int) -> np.ndarray:
        """``n`` gel images cycling through episodes and fingers at spread-out ticks (deterministic)."""
        self._need("gel images", self.gel_episodes)
        E = len(self.gel_episodes)
        out = []
        for k in range(n):
            i = self.gel_episodes[k % E]
            n_ticks = len(self._arrays(i)["gel_t"])
            rnd, per = k // E, -(-n // E)
            tick = min(n_ticks - 1, int((rnd + 0.5) / per * n_ticks))
            out.append(self.gel_image(i, tick, (k // E) % schema.N_FINGERS))
        return np.stack(out)
