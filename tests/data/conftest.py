"""Shared fixtures for the data tests: small synthetic episodes and datasets."""
from __future__ import annotations

import pytest

from hapticwam.data.episode import Episode
from hapticwam.data.manifest import DatasetWriter
from hapticwam.data.synthetic import synthetic_episode

GRID = (12, 9)       # (W, H) tactile taxels: small keeps the tests fast
RGB = (16, 16)       # (H, W)


def small_episode(task="waffles", seed=0, kind="nominal", duration=8.0):
    """(arrays, meta) of a small synthetic episode."""
    return synthetic_episode(task, seed, kind, duration=duration, tactile_grid=GRID, rgb_size=RGB)


@pytest.fixture
def episode_pair():
    return small_episode()


@pytest.fixture(scope="session")
def memory_episode():
    a, m = small_episode("carton", 3)
    return Episode(a, m, None)


def build_dataset(root, tasks=("waffles", "carton", "egg"), nominal=3, failures=1):
    """A finalized dataset at ``root``; returns the writer."""
    w = DatasetWriter(root, {"name": "test", "collect": {"val_fraction": 0.11}}, ["hapticwam", "collect"])
    for task in tasks:
        for i in range(nominal + failures):
            kind = "nominal" if i < nominal else "failure"
            a, m = small_episode(task, i, kind)
            w.add(f"{task}-{kind}-{i:03d}", a, m)
    w.finalize()
    return w


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "ds"
    build_dataset(root)
    return root


@pytest.fixture(scope="session")
def make_episode():
    return small_episode


@pytest.fixture(scope="session")
def make_dataset():
    return build_dataset


# --- damaged archives ---------------------------------------------------------------------

def member_data_offset(path, member: str) -> tuple[int, int]:
    """(offset, size) of ``member``'s compressed bytes inside the zip at ``path``."""
    import struct
    import zipfile
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        header = f.read(30)
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_len + extra_len, info.compress_size


def flip_member(path, member: str, n: int = 16, at: float = 0.5) -> None:
    """Invert ``n`` bytes of a deflated member at fraction ``at`` of its length (bit rot, a bad
    copy): mid-stream the CRC check fails (``BadZipFile``); at the start the deflate block header
    becomes invalid (``zlib.error``)."""
    off, size = member_data_offset(path, member)
    raw = bytearray(path.read_bytes())
    mid = off + int(size * at)
    raw[mid:mid + n] = bytes(255 - b for b in raw[mid:mid + n])
    path.write_bytes(bytes(raw))


@pytest.fixture(scope="session")
def flip():
    return flip_member
