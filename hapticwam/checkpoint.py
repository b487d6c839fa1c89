"""Checkpoint directories: deployed weights, config, normalizers, and the training state for resume.

A checkpoint is a directory::

    out_dir/weights.safetensors   model.state_dict() (contiguous CPU tensors; safetensors metadata
                                  carries the kind and schema version)
    out_dir/config.json           {"kind", "schema_version", "config", "extra", "created"}
    out_dir/normalizers.json      the normalisation statistics that travel with the weights
    out_dir/state/train_state.pt  optional: optimizer, scheduler, EMA, step, RNG states (torch.save)

Every save is atomic: the new checkpoint is written into a temporary directory beside
``out_dir``, every file is fsynced, and the directory is swapped in by rename (an atomic
``renameat2(RENAME_EXCHANGE)`` on Linux, else two renames), so a reader or a crash never sees a
half-written checkpoint; the temporary directories a killed save leaves are removed by the next
save.  Entries of an existing ``out_dir`` that the checkpoint does not own
(``metrics.jsonl``, reports, ``state/`` when no new training state is given) are carried over by
hard links.  :func:`load_checkpoint` fails with a :class:`CheckpointError` naming the path and
what is wrong (missing file, unknown schema version, wrong kind).
"""
from __future__ import annotations

import ctypes
import dataclasses
import datetime as _dt
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from hapticwam.errors import WorkbenchError
from hapticwam.fileio import fsync_path

CHECKPOINT_SCHEMA_VERSION = 1
WEIGHTS = "weights.safetensors"
CONFIG = "config.json"
NORMALIZERS = "normalizers.json"
STATE_DIR = "state"
TRAIN_STATE = "train_state.pt"
CONFIG_KEYS = ("kind", "schema_version", "config", "extra", "created")


class CheckpointError(WorkbenchError):
    """A checkpoint directory is missing, incomplete, of another schema version or another kind."""


# --- JSON -----------------------------------------------------------------------------------
def to_jsonable(obj, where: str = "value"):
    """``obj`` with dataclasses, tuples, numpy values and tensors turned into JSON types."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise CheckpointError(f"{where}: key {k!r} is not a string (JSON object keys must be)")
            out[k] = to_jsonable(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return obj                                   # json writes NaN / Infinity, and reads them back
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise CheckpointError(f"{where}: value of type {type(obj).__name__} is not JSON serialisable")


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing {what} file ({path.name})")
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: unreadable {what} ({e})") from None


# --- atomic directory writes ------------------------------------------------------------------
def _write_bytes_file(path: Path, write) -> None:
    with open(path, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def _write_json(path: Path, obj) -> None:
    _write_bytes_file(path, lambda f: f.write((json.dumps(obj, indent=1) + "\n").encode()))


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2); False where the call is unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (38, 22, 95):           # ENOSYS, EINVAL, EOPNOTSUPP: filesystem / kernel lacks it
        return False
    raise OSError(err, f"renameat2({a}, {b}, RENAME_EXCHANGE) failed: {os.strerror(err)}")


def _carry_over(old: Path, new: Path, owned: set[str]) -> None:
    """Hard-link (or copy) the entries of ``old`` that the new checkpoint does not own into ``new``."""
    for entry in old.iterdir():
        if entry.name in owned or (new / entry.name).exists():
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.copytree(entry, new / entry.name, symlinks=True, copy_function=_link_or_copy)
        else:
            _link_or_copy(entry, new / entry.name)


def _link_or_copy(src, dst) -> None:
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:
        shutil.copy2(src, dst, follow_symlinks=False)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _set_default_modes(root: Path) -> None:
    """mkdtemp makes 0700 directories (and safetensors 0600 files): give the usual umask modes."""
    mask = _umask()
    for dirpath, dirnames, filenames in os.walk(root):
        os.chmod(dirpath, 0o777 & ~mask)
        for f in filenames:
            p = os.path.join(dirpath, f)
            if not os.path.islink(p) and os.stat(p).st_nlink == 1:   # leave carried-over hard links alone
                os.chmod(p, 0o666 & ~mask)


def _swap_in(tmp: Path, out_dir: Path) -> None:
    """Make ``tmp`` become ``out_dir`` atomically; the previous ``out_dir`` (if any) is removed."""
    if out_dir.exists():
        if _exchange(tmp, out_dir):
            shutil.rmtree(tmp)                     # tmp now holds the previous checkpoint
        else:
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
            os.rmdir(old)
            os.rename(out_dir, old)
            os.rename(tmp, out_dir)
            shutil.rmtree(old)
    else:
        os.rename(tmp, out_dir)
    fsync_path(out_dir.parent)


def remove_stale_temporaries(out_dir) -> list[Path]:
    """Remove the ``.<name>.tmp-*`` directories that a save killed half way left beside
    ``out_dir`` (one process writes a checkpoint directory, so none of them is in use); returns
    them.  A ``.<name>.old-*`` directory is left alone: it may hold the only copy of the previous
    checkpoint."""
    out_dir = Path(out_dir).absolute()
    stale = sorted(p for p in out_dir.parent.glob(f".{out_dir.name}.tmp-*") if p.is_dir() and not p.is_symlink())
    for p in stale:
        shutil.rmtree(p, ignore_errors=True)
    return stale


# --- save -------------------------------------------------------------------------------------
def cpu_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``model.state_dict()`` as contiguous CPU tensors that share no memory (what safetensors needs)."""
    out, seen = {}, set()
    for k, v in model.state_dict().items():
        t = v.detach().to("cpu").contiguous()
        storage = t.untyped_storage()
        if t.numel() and (storage.data_ptr() in seen or storage.nbytes() != t.numel() * t.element_size()):
            t = t.clone()                          # tied weights or a view into a larger buffer
            storage = t.untyped_storage()
        if t.numel():
            seen.add(storage.data_ptr())
        out[k] = t
    return out


def save_checkpoint(out_dir, model: torch.nn.Module, kind: str, config: dict, normalizers: dict,
                    extra: dict | None = None, *, train_state: dict | None = None) -> None:
    """Write the checkpoint ``out_dir`` atomically (see the module docstring).

    ``model.state_dict()`` goes to ``weights.safetensors``; ``config`` / ``normalizers`` /
    ``extra`` must be JSON-serialisable (dataclasses, tuples, numpy values and tensors are
    converted).  ``train_state`` (optional, any ``torch.save``-able dict of tensors and plain
    Python values) goes to ``state/train_state.pt``; without it an existing ``state/`` is kept.
    """
    if not isinstance(kind, str) or not kind:
        raise CheckpointError(f"{out_dir}: kind must be a non-empty string, got {kind!r}")
    out_dir = Path(out_dir).absolute()
    doc = {"kind": kind, "schema_version": CHECKPOINT_SCHEMA_VERSION,
           "config": to_jsonable(config, f"{out_dir / CONFIG}: config"),
           "extra": to_jsonable(extra or {}, f"{out_dir / CONFIG}: extra"),
           "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    norms = to_jsonable(normalizers or {}, f"{out_dir / NORMALIZERS}: normalizers")
    tensors = cpu_state_dict(model)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        save_file(tensors, str(tmp / WEIGHTS),
                  metadata={"kind": kind, "schema_version": str(CHECKPOINT_SCHEMA_VERSION)})
        fsync_path(tmp / WEIGHTS)
        _write_json(tmp / CONFIG, doc)
        _write_json(tmp / NORMALIZERS, norms)
        owned = {WEIGHTS, CONFIG, NORMALIZERS}
        if train_state is not None:
            (tmp / STATE_DIR).mkdir()
            _write_bytes_file(tmp / STATE_DIR / TRAIN_STATE, lambda f: torch.save(train_state, f))
            fsync_path(tmp / STATE_DIR)
            owned.add(STATE_DIR)
        if out_dir.is_dir():
            _carry_over(out_dir, tmp, owned)
        elif out_dir.exists():
            raise CheckpointError(f"{out_dir}: exists and is not a directory; refusing to replace it")
        _set_default_modes(tmp)
        fsync_path(tmp)
        _swap_in(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --- load -------------------------------------------------------------------------------------
def _kinds(expected_kind) -> tuple[str, ...] | None:
    if expected_kind is None:
        return None
    if isinstance(expected_kind, str):
        return (expected_kind,)
    return tuple(expected_kind)


def read_checkpoint_config(ckpt_dir, expected_kind: str | Iterable[str] | None = None) -> dict:
    """The validated ``config.json`` document of a checkpoint (cheap: reads no weights)."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        raise CheckpointError(f"{ckpt_dir}: no checkpoint directory here")
    doc = _read_json(ckpt_dir / CONFIG, "checkpoint config")
    if not isinstance(doc, dict):
        raise CheckpointError(f"{ckpt_dir / CONFIG}: expected a JSON object")
    missing = [k for k in CONFIG_KEYS if k not in doc]
    if missing:
        raise CheckpointError(f"{ckpt_dir / CONFIG}: missing keys {missing} (expected {list(CONFIG_KEYS)})")
    if doc["schema_version"] != CHECKPOINT_SCHEMA_VERSION:
        raise CheckpointError(f"{ckpt_dir / CONFIG}: unknown checkpoint schema version {doc['schema_version']!r} "
                              f"(this code reads version {CHECKPOINT_SCHEMA_VERSION})")
    kinds = _kinds(expected_kind)
    if kinds is not None and doc["kind"] not in kinds:
        want = kinds[0] if len(kinds) == 1 else " or ".join(kinds)
        raise CheckpointError(f"{ckpt_dir}: this is a {doc['kind']!r} checkpoint, but a {want!r} checkpoint "
                              f"was expected")
    return doc


def load_checkpoint(ckpt_dir, expected_kind: str | Iterable[str] | None = None,
                    device: str | torch.device = "cpu") -> tuple[dict, dict, dict, dict]:
    """``(state_dict, config, normalizers, meta)`` of the checkpoint directory ``ckpt_dir``.

    ``meta`` is ``{"kind", "schema_version", "created", "extra", "path", "has_train_state"}``.
    Raises :class:`CheckpointError` naming the path and the problem.
    """
    ckpt_dir = Path(ckpt_dir)
    doc = read_checkpoint_config(ckpt_dir, expected_kind)
    wpath = ckpt_dir / WEIGHTS
    if not wpath.is_file():
        raise CheckpointError(f"{wpath}: missing weights file ({WEIGHTS})")
    try:
        state = load_file(str(wpath), device=str(device))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{wpath}: unreadable weights ({type(e).__name__}: {e})") from None
    normalizers = _read_json(ckpt_dir / NORMALIZERS, "normalizers")
    meta = {"kind": doc["kind"], "schema_version": doc["schema_version"], "created": doc["created"],
            "extra": doc["extra"], "path": str(ckpt_dir), "has_train_state": has_train_state(ckpt_dir)}
    return state, doc["config"], normalizers, meta


def load_into(model: torch.nn.Module, state: dict, source="<checkpoint>") -> None:
    """``model.load_state_dict(state)`` with an error that names the missing / unexpected keys."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    bad = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unexpected or bad:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:8]}{' ...' if len(missing) > 8 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}")
        if bad:
            parts.append("shape mismatch " + ", ".join(
                f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}" for k in bad[:8]))
        raise CheckpointError(f"{source}: weights do not fit {type(model).__name__}: " + "; ".join(parts))
    model.load_state_dict(state)


# --- training state ---------------------------------------------------------------------------
def train_state_path(ckpt_dir) -> Path:
    return Path(ckpt_dir) / STATE_DIR / TRAIN_STATE


def has_train_state(ckpt_dir) -> bool:
    return train_state_path(ckpt_dir).is_file()


def load_train_state(ckpt_dir, expected_kind: str | None = None) -> dict:
    """The dict saved as ``train_state`` by :func:`save_checkpoint` (loaded on the CPU)."""
    if expected_kind is not None:
        read_checkpoint_config(ckpt_dir, expected_kind)
    path = train_state_path(ckpt_dir)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing training state (nothing to resume from in {ckpt_dir})")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                          # torch raises several types for corrupt files
        raise CheckpointError(f"{path}: unreadable training state ({type(e).__name__}: {e})") from None
