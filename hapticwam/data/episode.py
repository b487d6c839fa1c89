"""One episode on disk: atomic save, content checksum, validated load.

An episode is one ``.npz`` file (``np.savez_compressed``) whose arrays are keyed
``"<stream>/<field>"`` exactly as :func:`hapticwam.data.schema.stream_spec` lists them,
each with a leading time axis, plus one ``"<stream>/t"`` float64 timestamp array per
stream and a JSON string under ``"meta"``.  Every problem found on load raises
:class:`EpisodeError`, whose message names the file, the field and what was expected.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hapticwam.data import schema
from hapticwam.errors import WorkbenchError
from hapticwam.fileio import atomic_write, fsync_path

STREAMS = tuple(schema.RATES)                      # robot, wrench, object, action, rgb, tactile
REQUIRED_STREAMS = ("robot", "wrench", "action")   # every episode has these
OPTIONAL_STREAMS = ("object", "rgb", "tactile")    # may be absent (listed in meta.streams_present)
META_KEYS = ("schema_version", "task", "seed", "kind", "failure_mode", "text", "rates",
             "tactile_grid", "rgb_size", "duration", "outcome", "hidden", "streams_present")
OUTCOME_KEYS = ("level", "success", "pinch_peak_n", "grasp_label", "damaged", "cracked")
GRASP_LABELS = ("clean",) + schema.FAILURE_MODES
RATE_TOLERANCE = 0.02   # median dt may differ from 1 / rate by at most 2 %


class EpisodeError(WorkbenchError):
    """An episode file or in-memory episode breaks the data contract."""


def _fail(source, fld: str, problem: str) -> None:
    raise EpisodeError(f"{source}: {fld}: {problem}")


# --- canonical content ----------------------------------------------------------------------
def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"meta value of type {type(obj).__name__} is not JSON serialisable")


def canonical_meta_json(meta: dict) -> str:
    """The meta dict as canonical JSON (sorted keys, no whitespace); what the file stores."""
    return json.dumps(meta, sort_keys=True, separators=(",", ":"), default=_json_default)


def checksum_episode(arrays: dict[str, np.ndarray], meta: dict) -> str:
    """sha256 over (sorted key, dtype, shape, bytes) of every array and the canonical meta JSON.

    Independent of zip timestamps and compression, so two writes of the same content agree.
    """
    h = hashlib.sha256()

    def put(b: bytes) -> None:
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)

    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        put(key.encode())
        put(a.dtype.str.encode())
        put(repr(tuple(a.shape)).encode())
        put(a.tobytes())
    put(b"meta")
    put(canonical_meta_json(meta).encode())
    return h.hexdigest()


# --- save -----------------------------------------------------------------------------------
def save_episode(path, arrays: dict[str, np.ndarray], meta: dict) -> str:
    """Write ``arrays`` + ``meta`` to ``path`` atomically; return the content checksum.

    The file is written to a temporary file in the same directory, fsynced, then moved into
    place with ``os.replace``, so a reader never sees a half-written episode.
    """
    path = Path(path)
    if "meta" in arrays:
        raise EpisodeError(f"{path}: meta: pass meta as its own argument, not inside arrays")
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    meta_json = canonical_meta_json(meta)
    atomic_write(path, lambda f: np.savez_compressed(f, meta=np.array(meta_json), **arrays))
    fsync_path(path.parent)
    return checksum_episode(arrays, json.loads(meta_json))


# --- episode --------------------------------------------------------------------------------
@dataclass
class Episode:
    """A decoded episode: ``arrays`` keyed ``"<stream>/<field>"``, ``meta`` dict, source ``path``."""
    arrays: dict[str, np.ndarray]
    meta: dict
    path: str | None = None
    _checksum: str | None = field(default=None, repr=False, compare=False)

    @property
    def name(self) -> str:
        if self.path is not None:
            return Path(self.path).stem
        return str(self.meta.get("name") or f"{self.meta.get('task')}-{self.meta.get('kind')}-{self.meta.get('seed')}")

    @property
    def duration(self) -> float:
        return float(self.meta["duration"])

    @property
    def streams_present(self) -> list[str]:
        return list(self.meta.get("streams_present", []))

    def has(self, name: str) -> bool:
        """Whether stream ``name`` (e.g. ``"tactile"``) was recorded."""
        return name in self.streams_present and f"{name}/t" in self.arrays

    def times(self, name: str) -> np.ndarray:
        """Timestamps ``(T,)`` float64 of stream ``name``."""
        key = f"{name}/t"
        if key not in self.arrays:
            raise EpisodeError(f"{self.path or self.name}: {key}: stream {name!r} is not in this episode "
                               f"(present: {self.streams_present})")
        return self.arrays[key]

    def stream(self, name: str) -> dict[str, np.ndarray]:
        """All fields of stream ``name`` without the prefix, e.g. ``{"t": ..., "state": ...}``."""
        self.times(name)
        prefix = f"{name}/"
        return {k[len(prefix):]: v for k, v in self.arrays.items() if k.startswith(prefix)}

    def checksum(self) -> str:
        if self._checksum is None:
            self._checksum = checksum_episode(self.arrays, self.meta)
        return self._checksum


# what reading a damaged archive raises: a bad zip directory or CRC, a bit-flip inside a deflated
# member (zlib), a truncated member (EOF), a bad .npy header (ValueError / struct), a member
# that needs pickle (ValueError), a wrong magic or a file that is no zip at all
ARCHIVE_ERRORS = (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error, struct.error, KeyError)


def _open_archive(path: str):
    """The open ``NpzFile`` of ``path``; an :class:`EpisodeError` naming the file otherwise."""
    try:
        z = np.load(path, allow_pickle=False)
    except ARCHIVE_ERRORS as e:
        _fail(path, "file", f"is not a readable .npz archive ({type(e).__name__}: {e})")
    if not isinstance(z, np.lib.npyio.NpzFile):        # a lone .npy (np.load returned its array)
        _fail(path, "file", f"is a single .npy array ({getattr(z, 'dtype', '?')} {getattr(z, 'shape', '?')}), "
                            f"expected a .npz archive of named arrays")
    return z


def _read_member(z, path: str, key: str) -> np.ndarray:
    """One member of an open archive; an :class:`EpisodeError` naming the file and the member."""
    try:
        return z[key]
    except ARCHIVE_ERRORS as e:
        if isinstance(e, ValueError) and "pickle" in str(e):   # object arrays need pickle, never allowed
            _fail(path, key, f"unreadable array ({e}); expected a plain numeric or string array")
        _fail(path, key, f"unreadable member ({type(e).__name__}: {e}); the archive is corrupt or truncated")


def _decode_meta(raw: np.ndarray | None, path: str) -> dict:
    if raw is None:
        _fail(path, "meta", "missing (expected a JSON string under key 'meta')")
    if raw.shape != () or raw.dtype.kind != "U":
        _fail(path, "meta", f"expected a 0-d unicode JSON string, got dtype {raw.dtype} shape {raw.shape}")
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as e:
        _fail(path, "meta", f"is not valid JSON ({e})")
    if not isinstance(meta, dict):
        _fail(path, "meta", f"expected a JSON object, got {type(meta).__name__}")
    return meta


def load_episode(path, validate: bool = True) -> Episode:
    """Read and (by default) validate one episode file; raises :class:`EpisodeError`.

    Every way an archive can fail to read (not a zip, a lone ``.npy``, a truncated or
    bit-flipped member, an object array, bad meta JSON) and every schema violation (dtype,
    shape, NaN, rates, a future schema version) is an :class:`EpisodeError` naming the file
    and the member or field.
    """
    path = str(path)
    if not os.path.isfile(path):
        _fail(path, "file", "does not exist")
    with _open_archive(path) as z:
        arrays = {k: _read_member(z, path, k) for k in z.files}
    meta = _decode_meta(arrays.pop("meta", None), path)
    if validate:
        validate_episode(arrays, meta, source=path)
    return Episode(arrays=arrays, meta=meta, path=path)


def read_meta(path) -> dict:
    """Only the meta dict of an episode file (cheap: decodes no other array)."""
    path = str(path)
    if not os.path.isfile(path):
        _fail(path, "file", "does not exist")
    with _open_archive(path) as z:
        raw = _read_member(z, path, "meta") if "meta" in z.files else None
    return _decode_meta(raw, path)


# --- validation -----------------------------------------------------------------------------
def validate_meta(meta: dict, source="<episode>") -> None:
    if not isinstance(meta, dict):
        _fail(source, "meta", f"expected a JSON object, got {type(meta).__name__}")
    if "schema_version" not in meta:
        _fail(source, "meta.schema_version", "missing")
    if meta["schema_version"] != schema.SCHEMA_VERSION:
        _fail(source, "meta.schema_version",
              f"unknown schema version {meta['schema_version']!r} (this code reads version {schema.SCHEMA_VERSION})")
    for k in META_KEYS:
        if k not in meta:
            _fail(source, f"meta.{k}", "missing")
    if meta["task"] not in schema.TASKS:
        _fail(source, "meta.task", f"{meta['task']!r} is not one of {schema.TASKS}")
    if meta["kind"] not in schema.KINDS:
        _fail(source, "meta.kind", f"{meta['kind']!r} is not one of {schema.KINDS}")
    fm = meta["failure_mode"]
    if meta["kind"] == "failure" and fm not in schema.FAILURE_MODES:
        _fail(source, "meta.failure_mode", f"{fm!r}: a failure episode needs one of {schema.FAILURE_MODES}")
    if meta["kind"] == "nominal" and fm is not None:
        _fail(source, "meta.failure_mode", f"{fm!r}: a nominal episode needs null")
    if not isinstance(meta["seed"], int):
        _fail(source, "meta.seed", f"expected an integer, got {meta['seed']!r}")
    dur = meta["duration"]
    if not isinstance(dur, (int, float)) or not math.isfinite(dur) or dur <= 0:
        _fail(source, "meta.duration", f"expected a positive number of seconds, got {dur!r}")
    for k, n in (("tactile_grid", 2), ("rgb_size", 2)):
        v = meta[k]
        if not (isinstance(v, (list, tuple)) and len(v) == n and all(isinstance(x, int) and x > 0 for x in v)):
            _fail(source, f"meta.{k}", f"expected {n} positive integers, got {v!r}")
    rates = meta["rates"]
    if not isinstance(rates, dict):
        _fail(source, "meta.rates", f"expected a dict of stream -> Hz, got {rates!r}")
    for s, hz in rates.items():
        if s in schema.RATES and hz != schema.RATES[s]:
            _fail(source, f"meta.rates.{s}", f"rate mismatch: {hz} Hz recorded, schema says {schema.RATES[s]} Hz")
    out = meta["outcome"]
    if not isinstance(out, dict):
        _fail(source, "meta.outcome", f"expected a dict, got {out!r}")
    for k in OUTCOME_KEYS:
        if k not in out:
            _fail(source, f"meta.outcome.{k}", "missing")
    if out["level"] not in (0, 1, 2, 3):
        _fail(source, "meta.outcome.level", f"expected 0..3, got {out['level']!r}")
    if out["grasp_label"] not in GRASP_LABELS:
        _fail(source, "meta.outcome.grasp_label", f"{out['grasp_label']!r} is not one of {GRASP_LABELS}")
    for k in ("success", "damaged", "cracked"):
        if not isinstance(out[k], bool):
            _fail(source, f"meta.outcome.{k}", f"expected a bool, got {out[k]!r}")
    if not isinstance(meta["hidden"], dict):
        _fail(source, "meta.hidden", f"expected a dict, got {meta['hidden']!r}")
    sp = meta["streams_present"]
    if not isinstance(sp, list) or any(s not in STREAMS for s in sp):
        _fail(source, "meta.streams_present", f"expected a list drawn from {STREAMS}, got {sp!r}")
    for s in REQUIRED_STREAMS:
        if s not in sp:
            _fail(source, "meta.streams_present", f"missing required stream {s!r}")


def validate_episode(arrays: dict[str, np.ndarray], meta: dict, source="<episode>") -> None:
    """Check arrays + meta against the schema; raise :class:`EpisodeError` on the first problem."""
    validate_meta(meta, source)
    spec = schema.stream_spec(tuple(meta["tactile_grid"]), tuple(meta["rgb_size"]))
    present = set(meta["streams_present"])
    known = set(spec) | {f"{s}/t" for s in STREAMS}
    for key in sorted(arrays):
        if key not in known:
            _fail(source, key, "unexpected array (not in schema.stream_spec or a stream's /t)")
        if key.split("/", 1)[0] not in present:
            _fail(source, key, f"array of stream {key.split('/', 1)[0]!r}, which meta.streams_present "
                               f"{sorted(present)} does not list")
    for s in STREAMS:
        if s in present:
            _validate_stream(arrays, s, spec, float(meta["duration"]), source)


def _validate_stream(arrays, s: str, spec, duration: float, source) -> None:
    tkey = f"{s}/t"
    if tkey not in arrays:
        _fail(source, tkey, f"missing stream timestamps (stream {s!r} is listed in meta.streams_present)")
    t = arrays[tkey]
    if t.dtype != np.float64 or t.ndim != 1:
        _fail(source, tkey, f"expected float64 of shape (T,), got {t.dtype} {t.shape}")
    if len(t) < 2:
        _fail(source, tkey, f"expected at least 2 samples, got {len(t)}")
    if not np.all(np.isfinite(t)):
        _fail(source, tkey, "NaN or infinite timestamp")
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        _fail(source, tkey, f"non-monotonic timestamps: t[{i}]={t[i]:.6f} >= t[{i + 1}]={t[i + 1]:.6f} "
                            f"(expected strictly increasing)")
    rate = schema.RATES[s]
    med = float(np.median(dt))
    if abs(med * rate - 1.0) > RATE_TOLERANCE:
        _fail(source, tkey, f"rate mismatch: median dt {med:.6f} s ({1.0 / med:.3f} Hz), expected "
                            f"{1.0 / rate:.6f} s ({rate} Hz) within {RATE_TOLERANCE:.0%}")
    if t[0] < -1e-9 or t[-1] > duration + 1.0 / rate + 1e-9:
        _fail(source, tkey, f"timestamps span [{t[0]:.4f}, {t[-1]:.4f}] s, expected within "
                            f"[0, duration={duration:.4f}] s")
    for key, (shape, dtype) in spec.items():
        if not key.startswith(s + "/"):
            continue
        if key not in arrays:
            _fail(source, key, f"missing field (expected {dtype} of shape (T, {', '.join(map(str, shape))}))")
        a = arrays[key]
        want = (len(t),) + tuple(shape)
        if a.dtype != np.dtype(dtype):
            _fail(source, key, f"wrong dtype {a.dtype}, expected {dtype}")
        if tuple(a.shape) != want:
            _fail(source, key, f"wrong shape {tuple(a.shape)}, expected {want} (T={len(t)} from {tkey})")
        if a.dtype.kind == "f":
            _check_finite(a, key, source)
            _check_magnitude(a, key, source)


# physically impossible magnitudes: a diverged simulation (MuJoCo resets the state after it)
MAX_ABS = {"object/pos": 10.0, "robot/ee_pos": 10.0, "wrench/est": 1e4, "tactile/state": 1e4,
           "tactile/fields": 1e4, "robot/qd": 1e3}


def _check_magnitude(a: np.ndarray, key: str, source) -> None:
    lim = MAX_ABS.get(key)
    if lim is None or a.size == 0:
        return
    m = float(np.nanmax(np.abs(a.astype(np.float32))))
    if m > lim:
        _fail(source, key, f"value of magnitude {m:.3g} exceeds the physical bound {lim:g} "
                           f"(a diverged simulation?)")


def _check_finite(a: np.ndarray, key: str, source) -> None:
    if key == "tactile/state":
        bad = ~np.isfinite(a)
        bad[..., list(schema.COP_COLUMNS)] = np.isinf(a[..., list(schema.COP_COLUMNS)])
    else:
        if np.isfinite(a).all():    # fast path
            return
        bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        allowed = (f"; NaN is allowed only in tactile/state columns {schema.COP_COLUMNS} (CoP)"
                   if key.startswith("tactile/") else "")
        _fail(source, key, f"NaN or infinite value at index {idx} ({int(bad.sum())} in total), "
                           f"expected finite{allowed}")

