"""Dataset directories: ``DIR/manifest.json`` + ``DIR/episodes/<name>.npz``.

The manifest records the schema version, the command and config that produced the data,
the stream rates and one entry per episode::

    {"schema_version", "created_by", "profile", "config", "rates",
     "episodes": [{"name", "file", "task", "seed", "kind", "failure_mode", "outcome",
                   "checksum", "split", "duration"}, ...]}

One process writes a dataset (:class:`DatasetWriter`): workers either hand arrays + meta
back to it (``add``) or write their own episode file with :func:`write_episode` and hand
back the entry (``register``).  The manifest lists episodes in a fixed order (task, kind,
seed, name: :func:`entry_order`), whatever order they were registered in.  Every write is atomic, so an interrupted collection can
be resumed: ``has(name)`` tells which episodes are finished.  ``finalize()`` assigns the
train/validation split (validation only from nominal episodes).
"""
from __future__ import annotations

import hashlib
import json
import math
import re
import shlex
from pathlib import Path

from hapticwam.configs import CollectConfig, with_recorded_defaults
from hapticwam.data import schema
from hapticwam.data.episode import checksum_episode, canonical_meta_json, save_episode, validate_episode
from hapticwam.errors import WorkbenchError
from hapticwam.fileio import write_json

MANIFEST = "manifest.json"
EPISODE_DIR = "episodes"
SPLITS = ("train", "val")
MANIFEST_KEYS = ("schema_version", "created_by", "profile", "config", "rates", "episodes")
ENTRY_KEYS = ("name", "file", "task", "seed", "kind", "failure_mode", "outcome", "checksum", "split", "duration")
ENTRY_META_KEYS = ("task", "seed", "kind", "failure_mode", "outcome", "duration")   # copied from meta
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class DatasetError(WorkbenchError):
    """A dataset directory or manifest is unusable (names the manifest and what is wrong)."""


def _check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME.match(name) or name.endswith(".npz"):
        raise DatasetError(f"episode name {name!r} must match {_NAME.pattern} (letters, digits, _ . -) "
                           f"and carry no .npz suffix")


def episode_file(name: str) -> str:
    """Path of an episode relative to the dataset directory."""
    return f"{EPISODE_DIR}/{name}.npz"


def make_entry(name: str, meta: dict, checksum: str) -> dict:
    """The manifest entry of an episode (split unassigned until ``finalize``)."""
    _check_name(name)
    meta = json.loads(canonical_meta_json(meta))
    entry = {"name": name, "file": episode_file(name)}
    entry.update({k: meta[k] for k in ENTRY_META_KEYS})
    entry.update(checksum=checksum, split=None)
    return {k: entry[k] for k in ENTRY_KEYS}


def write_episode(out_dir, name: str, arrays: dict, meta: dict) -> dict:
    """Validate and atomically write ``out_dir/episodes/<name>.npz``; return its manifest entry.

    Safe to call from worker processes: it touches no manifest.  Pass the entry to
    :meth:`DatasetWriter.register` in the writing process.
    """
    _check_name(name)
    path = Path(out_dir) / episode_file(name)
    validate_episode(arrays, meta, source=str(path))
    checksum = save_episode(path, arrays, meta)
    return make_entry(name, meta, checksum)


def read_manifest(directory) -> dict:
    """The parsed ``manifest.json`` of a dataset directory; raises :class:`DatasetError`."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{path}: no manifest (is {directory} a dataset directory?)")
    try:
        with open(path) as f:
            manifest = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: unreadable manifest ({e})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("episodes"), list):
        raise DatasetError(f"{path}: expected a JSON object with an 'episodes' list")
    return manifest


def episode_paths(directory, split: str | None = None, task: str | None = None,
                  kind: str | None = None) -> list[str]:
    """Absolute paths of the dataset's episodes in manifest order, optionally filtered."""
    manifest = read_manifest(directory)
    if split is not None and split not in SPLITS:
        raise DatasetError(f"split must be one of {SPLITS}, got {split!r}")
    root = Path(directory).resolve()
    out = []
    for e in manifest["episodes"]:
        if split is not None and e.get("split") not in SPLITS:
            raise DatasetError(f"{root / MANIFEST}: episodes[{e.get('name')!r}].split is unassigned "
                               f"(run DatasetWriter.finalize) but split={split!r} was requested")
        if ((split is None or e["split"] == split) and (task is None or e["task"] == task)
                and (kind is None or e["kind"] == kind)):
            out.append(str(root / e["file"]))
    return out


def entry_order(entry: dict) -> tuple:
    """Where an episode goes in a manifest: task (``schema.TASKS`` order), kind (nominal first),
    seed, name.  The order is fixed by the content, never by which worker finished first, so two
    identical collections write byte-identical manifests (and samplers and fitted normalisers
    that walk the manifest see the same order)."""
    task, kind, seed = entry.get("task"), entry.get("kind"), entry.get("seed")
    return (schema.TASKS.index(task) if task in schema.TASKS else len(schema.TASKS), str(task),
            schema.KINDS.index(kind) if kind in schema.KINDS else len(schema.KINDS), str(kind),
            seed if isinstance(seed, int) else -1, str(entry.get("name")))


def manifest_fingerprint(directory) -> str:
    """sha256 of a dataset's episodes (name, content checksum, split) in :func:`entry_order`: what
    a training run records of its data, so a resume can refuse a dataset that changed."""
    entries = sorted(read_manifest(directory)["episodes"], key=entry_order)
    doc = [[e.get("name"), e.get("checksum"), e.get("split")] for e in entries]
    return hashlib.sha256(json.dumps(doc, separators=(",", ":")).encode()).hexdigest()


def _val_rank(entry: dict) -> str:
    return hashlib.sha256(f"{entry['task']}:{entry['seed']}:{entry['name']}".encode()).hexdigest()


def assign_splits(entries: list[dict], val_fraction: float) -> dict[str, str]:
    """``{name: "train" | "val"}``; validation drawn only from nominal episodes.

    ``round(val_fraction * n_episodes)`` validation episodes in all (the paper: 0.11 x 855 =
    94), shared among tasks in proportion to their episode counts (largest remainder,
    ties in ``schema.TASKS`` order), at least one per task that has >= 2 nominal episodes
    (when ``val_fraction > 0``) and never a task's last nominal episode.  Within a task the
    validation episodes are the nominal ones ranked first by a hash of (task, seed, name),
    so the choice is deterministic and independent of the order episodes were collected in.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise DatasetError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = {t: i for i, t in enumerate(schema.TASKS)}
    tasks = sorted({e["task"] for e in entries}, key=lambda t: (order.get(t, len(order)), t))
    counts = {t: sum(e["task"] == t for e in entries) for t in tasks}
    n_total = sum(counts.values())
    n_val = int(math.floor(val_fraction * n_total + 0.5))
    exact = {t: n_val * counts[t] / n_total for t in tasks} if n_total else {}
    quota = {t: int(math.floor(exact[t])) for t in tasks}
    left = n_val - sum(quota.values())
    for t in sorted(tasks, key=lambda t: (-(exact[t] - quota[t]), order.get(t, len(order)), t))[:left]:
        quota[t] += 1
    split = {e["name"]: "train" for e in entries}
    for t in tasks:
        nominal = sorted((e for e in entries if e["task"] == t and e["kind"] == "nominal"), key=_val_rank)
        k = quota[t]
        if val_fraction > 0 and len(nominal) >= 2:
            k = max(k, 1)
        k = min(k, max(len(nominal) - 1, 0))
        for e in nominal[:k]:
            split[e["name"]] = "val"
    return split


def first_difference(stored, now, where: str = "config", missing_ok: bool = False) -> str | None:
    """The first key path at which two JSON documents differ, with both values; None if equal.

    ``missing_ok``: a key that only one side has is no difference (a field added or removed by a
    newer version of the code, not by the run)."""
    stored, now = json.loads(json.dumps(stored, sort_keys=True)), json.loads(json.dumps(now, sort_keys=True))
    if isinstance(stored, dict) and isinstance(now, dict):
        for k in sorted(set(stored) | set(now)):
            if k not in stored or k not in now:
                if missing_ok:
                    continue
                side = "stored run lacks it" if k not in stored else "this run lacks it"
                return f"{where}.{k} ({side})"
            d = first_difference(stored[k], now[k], f"{where}.{k}", missing_ok)
            if d is not None:
                return d
        return None
    if stored != now:
        return f"{where}: stored {json.dumps(stored)[:80]}, now {json.dumps(now)[:80]}"
    return None


def _check_same_run(path: Path, manifest: dict, config: dict, profile) -> None:
    """Resuming into a dataset: the stored profile and config must be this run's (never overwritten)."""
    if manifest.get("profile") != profile:
        raise DatasetError(f"{path}: profile: the dataset was written with profile {manifest.get('profile')!r}, "
                           f"this run uses {profile!r}; resume with the same profile or write another directory")
    # both sides with the recorded defaults: a config (stored or given) that predates a field meant its default
    diff = first_difference(with_recorded_defaults(manifest.get("config")), with_recorded_defaults(config))
    if diff is not None:
        raise DatasetError(f"{path}: the dataset was written with another config ({diff}); resume with the same "
                           f"config or write another directory")


class DatasetWriter:
    """The single writer of a dataset directory (create, resume, add, finalize).

    Resuming (a manifest exists) refuses with a :class:`DatasetError` when the stored profile or
    config differs from this run's, so a resumed dataset never mixes two rigs and its manifest
    keeps describing every episode in it.
    """

    def __init__(self, out_dir, config_dict: dict, command, profile: str | None = None):
        self.root = Path(out_dir)
        self.manifest_path = self.root / MANIFEST
        self.config = dict(config_dict)
        self.command = command if isinstance(command, str) else shlex.join(map(str, command))
        profile = profile if profile is not None else self.config.get("name")
        if self.manifest_path.exists():
            manifest = read_manifest(self.root)
            found = manifest.get("schema_version")
            if found != schema.SCHEMA_VERSION:
                raise DatasetError(f"{self.manifest_path}: dataset has schema version {found!r}, this code "
                                   f"writes version {schema.SCHEMA_VERSION}; use another output directory")
            _check_same_run(self.manifest_path, manifest, self.config, profile)
            self._entries = {e["name"]: e for e in manifest["episodes"]}
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise DatasetError(f"{self.root}: directory is not empty and has no {MANIFEST}; "
                                   f"refusing to write a dataset into it")
            self._entries = {}
        self.profile = profile
        (self.root / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
        for stale in (self.root / EPISODE_DIR).glob(".*.tmp"):      # left by an interrupted write
            stale.unlink()
        self._write_manifest()

    # --- queries -------------------------------------------------------------------------
    @property
    def entries(self) -> list[dict]:
        """The registered episodes in the manifest's fixed order (:func:`entry_order`)."""
        return sorted(self._entries.values(), key=entry_order)

    def episode_path(self, name: str) -> Path:
        _check_name(name)
        return self.root / episode_file(name)

    def has(self, name: str, checksum: str | None = None) -> bool:
        """Whether episode ``name`` is registered and its file exists (and has ``checksum``)."""
        e = self._entries.get(name)
        if e is None or not (self.root / e["file"]).is_file():
            return False
        return checksum is None or e["checksum"] == checksum

    # --- writes --------------------------------------------------------------------------
    def add(self, name: str, arrays: dict, meta: dict) -> dict:
        """Write one episode atomically, then the manifest; return its entry.

        An episode already registered with identical content is left untouched.
        """
        if name in self._entries and self.has(name, checksum_episode(arrays, json.loads(canonical_meta_json(meta)))):
            return self._entries[name]
        return self.register(write_episode(self.root, name, arrays, meta))

    def register(self, entry: dict) -> dict:
        """Record an episode file written by :func:`write_episode` (e.g. in a worker)."""
        missing = [k for k in ENTRY_KEYS if k not in entry]
        if missing:
            raise DatasetError(f"{self.manifest_path}: entry for {entry.get('name')!r} lacks keys {missing}")
        _check_name(entry["name"])
        if entry["file"] != episode_file(entry["name"]):
            raise DatasetError(f"{self.manifest_path}: entry {entry['name']!r} has file {entry['file']!r}, "
                               f"expected {episode_file(entry['name'])!r}")
        if not (self.root / entry["file"]).is_file():
            raise DatasetError(f"{self.manifest_path}: entry {entry['name']!r}: file {self.root / entry['file']} "
                               f"does not exist")
        self._entries[entry["name"]] = dict(entry)
        self._write_manifest()
        return self._entries[entry["name"]]

    def finalize(self, val_fraction: float | None = None) -> dict:
        """Assign every episode's split and write the manifest; return the manifest."""
        if val_fraction is None:
            val_fraction = self.config.get("collect", {}).get("val_fraction", CollectConfig().val_fraction)
        split = assign_splits(self.entries, float(val_fraction))
        for name, s in split.items():
            self._entries[name]["split"] = s
        return self._write_manifest()

    def _write_manifest(self) -> dict:
        manifest = {
            "schema_version": schema.SCHEMA_VERSION,
            "created_by": self.command,
            "profile": self.profile,
            "config": self.config,
            "rates": dict(schema.RATES),
            "episodes": self.entries,
        }
        write_json(self.manifest_path, manifest, indent=1)
        return manifest
