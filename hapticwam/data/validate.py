"""Check a whole dataset directory: manifest, every episode, checksums, meta vs manifest.

``hapticwam validate DIR`` prints every
problem, each naming the file and the field, and exits 1 when there is any: every episode is
read, so one run reports every damaged or invalid file (an unreadable archive is an
:class:`~hapticwam.data.episode.EpisodeError` like any other).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hapticwam.data import schema
from hapticwam.data.episode import EpisodeError, load_episode
from hapticwam.data.manifest import (ENTRY_KEYS, ENTRY_META_KEYS, EPISODE_DIR, MANIFEST, MANIFEST_KEYS,
                                     SPLITS, DatasetError, episode_file, read_manifest)


def _norm(v):
    return json.loads(json.dumps(v, sort_keys=True))


def validate_dataset(directory) -> list[str]:
    """Every problem found in the dataset at ``directory`` (empty when it is sound)."""
    root = Path(directory)
    mpath = root / MANIFEST
    try:
        manifest = read_manifest(root)
    except DatasetError as e:
        return [str(e)]
    problems: list[str] = []
    version = manifest.get("schema_version")
    if version != schema.SCHEMA_VERSION:
        return [f"{mpath}: schema_version: unknown schema version {version!r} "
                f"(this code reads version {schema.SCHEMA_VERSION})"]
    for k in MANIFEST_KEYS:
        if k not in manifest:
            problems.append(f"{mpath}: {k}: missing")
    if "rates" in manifest and manifest["rates"] != schema.RATES:
        problems.append(f"{mpath}: rates: {manifest['rates']} differ from schema.RATES {schema.RATES}")

    seen: set[str] = set()
    listed: set[Path] = set()
    for i, entry in enumerate(manifest["episodes"]):
        where = f"{mpath}: episodes[{i}]"
        missing = [k for k in ENTRY_KEYS if k not in entry] if isinstance(entry, dict) else list(ENTRY_KEYS)
        if missing:
            problems.append(f"{where}: missing keys {missing}")
            continue
        name = entry["name"]
        where = f"{mpath}: episodes[{name!r}]"
        if not isinstance(name, str) or not isinstance(entry["file"], str):
            problems.append(f"{where}: name / file: expected strings, got {name!r} / {entry['file']!r}")
            continue
        if name in seen:
            problems.append(f"{where}: name: listed more than once")
        seen.add(name)
        if entry["file"] != episode_file(name):
            problems.append(f"{where}: file: {entry['file']!r}, expected {episode_file(name)!r}")
        if entry["split"] not in SPLITS:
            problems.append(f"{where}: split: {entry['split']!r}, expected one of {SPLITS} "
                            f"(unassigned: the collection was not finalized)")
        elif entry["split"] == "val" and entry["kind"] != "nominal":
            problems.append(f"{where}: split: a {entry['kind']!r} episode is in validation; "
                            f"validation holds nominal episodes only")
        path = root / entry["file"]
        listed.add(path.resolve())
        try:
            ep = load_episode(path)
        except EpisodeError as e:
            problems.append(str(e))
            continue
        actual = ep.checksum()
        if actual != entry["checksum"]:
            problems.append(f"{path}: checksum: manifest says {entry['checksum']}, file content hashes to {actual}")
        for k in ENTRY_META_KEYS:
            if _norm(ep.meta.get(k)) != _norm(entry[k]):
                problems.append(f"{path}: meta.{k}: {ep.meta.get(k)!r} differs from the manifest entry's {entry[k]!r}")
    edir = root / EPISODE_DIR
    if edir.is_dir():
        for f in sorted(edir.iterdir()):
            if f.resolve() not in listed:
                problems.append(f"{f}: file: not listed in {mpath}")
    return problems


def add_parser(sub) -> argparse.ArgumentParser:
    """``hapticwam validate DIR`` (the registration pattern: :mod:`hapticwam.cliargs`)."""
    p = sub.add_parser("validate", help="check a dataset directory", description=__doc__.splitlines()[0])
    p.add_argument("dir", help="dataset directory (holds manifest.json and episodes/)")
    return p


def run(args) -> int:
    problems = validate_dataset(args.dir)
    for p in problems:
        print(p)
    if problems:
        print(f"{args.dir}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    eps = read_manifest(args.dir)["episodes"]
    n_val = sum(e["split"] == "val" for e in eps)
    print(f"{args.dir}: OK, {len(eps)} episodes ({len(eps) - n_val} train, {n_val} val)")
    return 0
