"""The configs' checks: each failure is one ``ValueError`` line naming ``Class.field`` and what was expected."""
from __future__ import annotations

import dataclasses
import math
from typing import Mapping


def check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _name(obj, field: str) -> str:
    return f"{type(obj).__name__}.{field}"


def positive_ints(obj, *names: str, minimum: int = 1) -> None:
    """Each field in ``names`` is an integer (not a bool) >= ``minimum``."""
    for n in names:
        v = getattr(obj, n)
        check(isinstance(v, int) and not isinstance(v, bool) and v >= minimum,
              f"{_name(obj, n)} must be an integer >= {minimum}, got {v!r}")


def finite_numbers(obj, *names: str) -> None:
    """Each field in ``names`` is a finite int or float (not a bool)."""
    for n in names:
        v = getattr(obj, n)
        check(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
              f"{_name(obj, n)} must be a finite number, got {v!r}")


def bools(obj, *names: str) -> None:
    for n in names:
        check(isinstance(getattr(obj, n), bool), f"{_name(obj, n)} must be a bool, got {getattr(obj, n)!r}")


def strict_from_dict(cls, d: Mapping):
    """``cls(**d)``, unknown keys rejected in one line (a stored config from another version)."""
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    check(not unknown, f"{cls.__name__}.from_dict: unknown keys {unknown}")
    return cls(**dict(d))
