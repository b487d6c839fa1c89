"""What every ``hapticwam`` sub-command parses the same way: the profile, seeds, tasks, counts.

A sub-command module registers itself as :mod:`hapticwam.bench`'s do: ``add_parser(sub)``
adds its parser to the ``hapticwam`` sub-parsers and ``run(args) -> int`` runs it.  Every
command that trains, rolls out or evaluates takes :func:`add_config_args` (``--profile P``,
``--set SECTION.FIELD=VALUE``) and gets its :class:`~hapticwam.configs.ExperimentConfig`
from :func:`resolve_config` -- resolved once, then passed on as ``config=``.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys

from hapticwam.errors import UsageError, WorkbenchError

PROFILE_ENV = "HAPTICWAM_PROFILE"      # the profile when --profile is not given (default quick)
DEFAULT_PROFILE = "quick"


def add_config_args(p: argparse.ArgumentParser) -> None:
    """``--profile`` and ``--set`` (the same on every command that takes a profile)."""
    p.add_argument("--profile", default=None,
                   help=f"ci, quick, standard or paper (default: ${PROFILE_ENV} or {DEFAULT_PROFILE})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one setting of the profile, e.g. model.lora_rank=8 or eval.episode_seconds=5 "
                        "(value as JSON, else a string; repeat)")


def training_parser(sub, name: str, help: str, inputs=(("--data", "dataset directory"),),
                    out: str = "output directory", resume: bool = True) -> argparse.ArgumentParser:
    """A training command's parser: the required ``inputs`` (``(flag, help)``) and ``--out``, then
    ``--profile`` / ``--set`` and (``resume``) ``--resume``; the command adds its own flags after."""
    p = sub.add_parser(name, help=help)
    for flag, what in inputs:
        p.add_argument(flag, required=True, help=what)
    p.add_argument("--out", required=True, help=out)
    add_config_args(p)
    if resume:
        p.add_argument("--resume", action="store_true", help="continue the run in --out")
    return p


def profile_name(name: str | None) -> str:
    """``--profile`` (or ``$HAPTICWAM_PROFILE``, or ``quick``), checked against the profile table."""
    from hapticwam.configs import PROFILES
    where = "--profile" if name else PROFILE_ENV
    name = name or os.environ.get(PROFILE_ENV, DEFAULT_PROFILE)
    if name not in PROFILES:
        raise UsageError(f"{where} {name!r}: unknown profile; expected one of {sorted(PROFILES)}")
    return name


def resolve_config(args):
    """The command's :class:`~hapticwam.configs.ExperimentConfig`: its profile with the ``--set``
    overrides applied (a one-line :class:`UsageError` for an unknown profile, section, field or value)."""
    from hapticwam.configs import get_profile
    return get_profile(profile_name(getattr(args, "profile", None))).override(getattr(args, "overrides", None) or [])


def seed_range(value: str, option: str = "--seeds") -> list[int]:
    """``"101-120"`` (A <= B) or ``"101,105"`` -> seeds; a :class:`UsageError` naming ``option`` otherwise."""
    try:
        if "-" in value:
            a, b = (int(v) for v in value.split("-", 1))
            seeds = list(range(a, b + 1))
        else:
            seeds = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{option} {value!r}: expected A-B or a comma-separated list of integers") from None
    if not seeds:
        raise UsageError(f"{option} {value!r}: no seeds; expected A-B with A <= B or a comma-separated list")
    return seeds


def task_list(value, option: str = "--task") -> list[str]:
    """``"all"``, ``"egg"``, ``"egg,carton"`` (or a list of such, ``nargs="+"``; None: all) -> task names."""
    from hapticwam.data import schema
    values = [value] if isinstance(value, str) else list(value or ["all"])
    tasks = [t.strip() for v in values for t in v.split(",") if t.strip()]
    if tasks == ["all"]:
        return list(schema.TASKS)
    bad = [t for t in tasks if t not in schema.TASKS]
    if bad or not tasks:
        raise UsageError(f"{option} {' '.join(values)!r}: unknown task(s) {bad}; "
                         f"expected some of {schema.TASKS} or 'all'")
    return tasks


def count(minimum: int):
    """An argparse ``type``: an integer >= ``minimum``."""
    def parse(value: str) -> int:
        try:
            n = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{value!r} is not an integer") from None
        if n < minimum:
            raise argparse.ArgumentTypeError(f"{n}: expected an integer >= {minimum}")
        return n
    parse.__name__ = f"integer >= {minimum}"
    return parse


def _one_line(message: str, command: str | None) -> str:
    message = " ".join(str(message).split())             # one line, whatever the message held
    if message.startswith("hapticwam"):
        return message
    return f"hapticwam{' ' + command if command else ''}: error: {message}"


def _argparse_error(self: argparse.ArgumentParser, message: str):
    raise UsageError(f"{self.prog}: error: {message} (see {self.prog} --help)")


@contextlib.contextmanager
def _argparse_raises():
    """Every argparse parser (ours and the passthrough modules') raises :class:`UsageError`
    instead of printing its usage block and exiting, while the command parses its arguments."""
    saved = argparse.ArgumentParser.error
    argparse.ArgumentParser.error = _argparse_error
    try:
        yield
    finally:
        argparse.ArgumentParser.error = saved


def guarded(command: str | None, fn) -> int:
    """``fn()`` with the command's error contract: bad input (argparse's errors, every
    :class:`~hapticwam.errors.WorkbenchError`, a string ``SystemExit``) is one line on stderr and
    status 2, Ctrl-C status 130; anything else is a bug and keeps its traceback."""
    try:
        with _argparse_raises():
            return fn()
    except WorkbenchError as e:
        print(_one_line(str(e), command), file=sys.stderr)
        return 2
    except SystemExit as e:                      # a module's own ``raise SystemExit("message")``
        if isinstance(e.code, str):
            print(_one_line(e.code, command), file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print(f"hapticwam{' ' + command if command else ''}: interrupted", file=sys.stderr)
        return 130
