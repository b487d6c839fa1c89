"""The ``hapticwam`` command.

    hapticwam collect   --task {waffles,carton,egg,all} --nominal N --failures M --seed S --out DIR
                        [--workers W] [--profile P]
    hapticwam validate  DIR
    hapticwam study     {expert,touch} [--tasks ...] [--json FILE]
    hapticwam tour      [--out DIR]            rig pictures: scene, tactile modalities, a grasp
    hapticwam pretrain  --data DIR --out DIR [--profile P] [--resume]
    hapticwam train-teacher --data DIR --backbone DIR --out DIR [--profile P] [--resume]
    hapticwam train-readout --model DIR --data DIR --out DIR [--hidden-pcs K] [--close-windows N] [--touch]   a WAM's action readout
    hapticwam distill   --teacher DIR --data DIR [--rollouts DIR ...] --out DIR [--action-only]
    hapticwam train-dp  --data DIR --out DIR [--profile P] [--resume]
    hapticwam rollout   --policy DIR --task T --seeds A-B --out DIR
    hapticwam report    DIR [--out DIR]
    hapticwam evaluate  --model NAME=DIR ... [--tasks ...] [--seeds A-B] [--profile P] --out DIR
    hapticwam ablate    --student DIR --out DIR
    hapticwam ladder    --data DIR --out DIR [--model NAME=DIR ...] [--seeds A-B]   the learning ladder
    hapticwam view      [--replay PATH] [--policy DIR] [--port N]   (the UI lives in workbench/)
    hapticwam quickstart [--out DIR]          the README's main job

Every long command shows a progress bar; output directories are written atomically and
can be resumed.

Errors: a bad argument, dataset, episode, checkpoint or trials table (argparse's errors and
every :class:`hapticwam.errors.WorkbenchError`) is printed as one line on stderr naming the
argument or file and what was expected, and the command exits with status 2; Ctrl-C exits
with 130; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

from hapticwam.data import schema
from hapticwam.errors import UsageError, WorkbenchError


def _profile(name: str | None):
    from hapticwam.configs import PROFILES, get_profile
    name = name or os.environ.get("HAPTICWAM_PROFILE", "quick")
    if name not in PROFILES:
        where = "--profile" if name else "HAPTICWAM_PROFILE"
        raise UsageError(f"{where} {name!r}: unknown profile; expected one of {sorted(PROFILES)}")
    return get_profile(name)


def _tasks(value: str) -> list[str]:
    if value == "all":
        return list(schema.TASKS)
    tasks = [t.strip() for t in value.split(",") if t.strip()]
    bad = [t for t in tasks if t not in schema.TASKS]
    if bad or not tasks:
        raise UsageError(f"--task {value!r}: unknown task(s) {bad}; expected one of {schema.TASKS} or 'all'")
    return tasks


def _seed_range(value: str, option: str = "--seeds") -> list[int]:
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


def _count(minimum: int):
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


def cmd_collect(args) -> int:
    from hapticwam.sim.collect import collect, outcome_table
    cfg = _profile(args.profile)
    workers = args.workers if args.workers is not None else cfg.collect.workers
    t0 = time.time()
    manifest = collect(args.out, _tasks(args.task), args.nominal, args.failures, args.seed, workers, cfg,
                       command=["hapticwam", *sys.argv[1:]])
    n = len(manifest["episodes"])
    print(outcome_table(manifest))
    print(f"{n} episodes in {args.out} ({time.time() - t0:.0f} s); manifest: {Path(args.out) / 'manifest.json'}")
    return 0


def cmd_validate(args) -> int:
    from hapticwam.data.validate import main as validate_main
    return validate_main([args.dir])


def cmd_study(args) -> int:
    from hapticwam.sim import studies
    tasks = _tasks(args.tasks)
    if args.what == "expert":
        seeds = _seed_range(args.seeds)
        res = [studies.expert_success(t, seeds, workers=args.workers) for t in tasks]
        for r in res:
            print(f"{r['task']:<8} expert placed {r['successes']}/{r['trials']} "
                  f"({100 * r['success_rate']:.0f} %) on seeds {seeds[0]}-{seeds[-1]}")
    else:
        seeds = _seed_range(args.seeds)
        calib = _seed_range(args.calib_seeds, "--calib-seeds")
        shared = sorted(set(seeds) & set(calib))
        if shared:
            raise UsageError(f"--calib-seeds {args.calib_seeds!r}: shares seeds {shared} with --seeds {args.seeds!r}; "
                             f"the fixed grip is tuned on calibration seeds and tested on others")
        res = [studies.touch_matters(t, calib_seeds=calib, test_seeds=seeds, workers=args.workers) for t in tasks]
        print(studies.summarize_touch(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
        print(f"wrote {args.json}")
    return 0


def cmd_tour(args) -> int:
    from hapticwam.sim.tour import write_tour
    paths = write_tour(args.out, _profile(args.profile))
    for p in paths:
        print(p)
    return 0


def cmd_pretrain(args) -> int:
    from hapticwam.train.pretrain import pretrain
    report = pretrain(args.data, args.out, profile=_profile(args.profile).name, resume=args.resume)
    print(json.dumps(report, indent=1))
    return 0


def cmd_train_teacher(args) -> int:
    from hapticwam.train.teacher import train_teacher
    report = train_teacher(args.data, args.backbone, args.out, profile=_profile(args.profile).name,
                           resume=args.resume, finetune_from=args.finetune_from, locator_dir=args.locator)
    print(json.dumps(report, indent=1, default=str))
    return 0


def cmd_train_locator(args) -> int:
    from hapticwam.train.locator import locator_train_config, train_locator
    report = train_locator(args.data, args.out, locator_train_config(_profile(args.profile).name))
    print(json.dumps(report, indent=1, default=str))
    return 0


def cmd_train_readout(args) -> int:
    from hapticwam.models.readout import ReadoutConfig
    from hapticwam.train.readout import readout_train_config, train_readout
    report = train_readout(args.model, args.data, args.out,
                           readout_train_config(_profile(args.profile).name, close_windows=args.close_windows),
                           ReadoutConfig(hidden_pcs=args.hidden_pcs, touch=args.touch))
    print(json.dumps(report, indent=1))
    return 0


def cmd_distill(args) -> int:
    from hapticwam.train.distill import distill
    report = distill(args.teacher, args.data, args.out, rollouts=tuple(args.rollouts or ()),
                     profile=_profile(args.profile).name, resume=args.resume, action_only=args.action_only)
    print(json.dumps(report, indent=1, default=str))
    return 0


def cmd_train_dp(args) -> int:
    from hapticwam.train.dp import train_dp
    report = train_dp(args.data, args.out, profile=_profile(args.profile).name, resume=args.resume)
    print(json.dumps(report, indent=1, default=str))
    return 0


def cmd_rollout(args) -> int:
    from hapticwam.policy.rollout import rollout
    res = rollout(args.policy, args.task, _seed_range(args.seeds), args.out, profile=_profile(args.profile).name)
    print(json.dumps(res, indent=1, default=str))
    return 0


def cmd_report(args) -> int:
    from hapticwam.eval.report import main as report_main
    return report_main([args.dir] + (["--out", args.out] if args.out else []))


def cmd_passthrough(module: str):
    """Subcommands whose module parses its own arguments (``main(argv)``)."""
    def run(args) -> int:
        import importlib
        return int(importlib.import_module(module).main(args.rest) or 0)
    return run


def cmd_quickstart(args) -> int:
    from hapticwam.quickstart import quickstart
    return quickstart(args.out, profile=_profile(args.profile).name)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hapticwam", description="HapticWAM workbench")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("collect", help="collect scripted-expert demonstrations")
    c.add_argument("--task", default="all", help="waffles, carton, egg, a comma list, or all")
    c.add_argument("--nominal", type=_count(0), required=True, help="nominal demonstrations per task")
    c.add_argument("--failures", type=_count(0), default=0, help="deliberate failures per task")
    c.add_argument("--seed", type=_count(0), default=0)
    c.add_argument("--out", required=True)
    c.add_argument("--workers", type=_count(1), default=None)
    c.add_argument("--profile", default=None, help="ci, quick or paper (sensor sizes)")
    c.set_defaults(fn=cmd_collect)

    v = sub.add_parser("validate", help="check a dataset directory")
    v.add_argument("dir")
    v.set_defaults(fn=cmd_validate)

    s = sub.add_parser("study", help="measure the rig: expert success, touch-matters")
    s.add_argument("what", choices=["expert", "touch"])
    s.add_argument("--tasks", default="all")
    s.add_argument("--seeds", default="101-120", help="test starts, A-B or a comma list (default 101-120)")
    s.add_argument("--calib-seeds", default="1-10",
                   help="touch: the starts the fixed image-chosen grip is tuned on (default 1-10; not in --seeds)")
    s.add_argument("--workers", type=_count(1), default=2)
    s.add_argument("--json", default=None)
    s.set_defaults(fn=cmd_study)

    t = sub.add_parser("tour", help="pictures of the rig and its tactile modalities")
    t.add_argument("--out", default="runs/tour")
    t.add_argument("--profile", default=None)
    t.set_defaults(fn=cmd_tour)

    pr = sub.add_parser("pretrain", help="pretrain the frozen VAE and video backbone")
    pr.add_argument("--data", required=True)
    pr.add_argument("--out", required=True)
    pr.add_argument("--profile", default=None)
    pr.add_argument("--resume", action="store_true")
    pr.set_defaults(fn=cmd_pretrain)

    tt = sub.add_parser("train-teacher", help="train the tactile teacher")
    tt.add_argument("--data", required=True)
    tt.add_argument("--backbone", required=True)
    tt.add_argument("--out", required=True)
    tt.add_argument("--profile", default=None)
    tt.add_argument("--resume", action="store_true")
    tt.add_argument("--finetune-from", default=None, help="teacher checkpoint to fine-tune (sim/rollout stage)")
    tt.add_argument("--locator", default=None,
                    help="trained object locator (train-locator) for a profile whose model has object_locator")
    tt.set_defaults(fn=cmd_train_teacher)

    lc = sub.add_parser("train-locator", help="train the object locator (scene image -> object position)")
    lc.add_argument("--data", required=True)
    lc.add_argument("--out", required=True)
    lc.add_argument("--profile", default=None)
    lc.set_defaults(fn=cmd_train_locator)

    rd = sub.add_parser("train-readout", help="fit a frozen teacher's or student's action readout (beyond the paper)")
    rd.add_argument("--model", required=True, help="teacher or student checkpoint")
    rd.add_argument("--data", required=True)
    rd.add_argument("--out", required=True, help="the WAM with its readout (a checkpoint of the same kind)")
    rd.add_argument("--profile", default=None)
    rd.add_argument("--hidden-pcs", type=_count(0), default=8,
                    help="principal components of the pooled DiT hidden states it reads (0: the state alone)")
    rd.add_argument("--close-windows", type=_count(0), default=0,
                    help="extra windows per demonstration around its closing (default 0)")
    rd.add_argument("--touch", action="store_true",
                    help="it also reads touch: ACC's contact-package summary and, for a teacher, the measured contact state")
    rd.set_defaults(fn=cmd_train_readout)

    ds = sub.add_parser("distill", help="Haptic-Imagination Distillation of a student from a teacher")
    ds.add_argument("--teacher", required=True)
    ds.add_argument("--data", required=True)
    ds.add_argument("--rollouts", nargs="*", default=[])
    ds.add_argument("--out", required=True)
    ds.add_argument("--profile", default=None)
    ds.add_argument("--resume", action="store_true")
    ds.add_argument("--action-only", action="store_true", help="ablation: no contact/event matching")
    ds.set_defaults(fn=cmd_distill)

    dp = sub.add_parser("train-dp", help="train the Diffusion Policy baseline (nominal demonstrations only)")
    dp.add_argument("--data", required=True)
    dp.add_argument("--out", required=True)
    dp.add_argument("--profile", default=None)
    dp.add_argument("--resume", action="store_true")
    dp.set_defaults(fn=cmd_train_dp)

    ro = sub.add_parser("rollout", help="run a policy on the rig and record the rollouts as a dataset")
    ro.add_argument("--policy", required=True)
    ro.add_argument("--task", required=True, choices=list(schema.TASKS))
    ro.add_argument("--seeds", default="101-110")
    ro.add_argument("--out", required=True)
    ro.add_argument("--profile", default=None)
    ro.set_defaults(fn=cmd_rollout)

    rp = sub.add_parser("report", help="render the paper's tables and plots from recorded trials")
    rp.add_argument("dir")
    rp.add_argument("--out", default=None)
    rp.set_defaults(fn=cmd_report)

    for name, module, help_ in (
            ("evaluate", "hapticwam.eval.protocol", "closed-loop evaluation on shared starts (trials.csv)"),
            ("ablate", "hapticwam.eval.ablate", "contact-imagination ablation and endpoint-error probe"),
            ("ladder", "hapticwam.eval.ladder", "the learning ladder: replay, BC rungs and the models on shared starts"),
            ("view", "workbench.view", "Viser 3D view of the rig (live or replay); prints the URL")):
        sp = sub.add_parser(name, help=help_, add_help=False)
        sp.add_argument("rest", nargs=argparse.REMAINDER)
        sp.set_defaults(fn=cmd_passthrough(module))

    q = sub.add_parser("quickstart", help="the main job on the quick profile")
    q.add_argument("--out", default="runs/quickstart")
    q.add_argument("--profile", default=None)
    q.set_defaults(fn=cmd_quickstart)
    return p


PASSTHROUGH = {"evaluate": "hapticwam.eval.protocol", "ablate": "hapticwam.eval.ablate", "view": "workbench.view",
               "ladder": "hapticwam.eval.ladder"}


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


def _check_profile_option(argv: list[str]) -> None:
    """``--profile P`` of a passthrough command names a known profile (they parse it themselves)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--profile", default=None)
    known, _ = pre.parse_known_args(argv)
    if known.profile is not None:
        _profile(known.profile)


def _check_model_options(argv: list[str]) -> None:
    """Every ``--model NAME=DIR`` of ``evaluate`` / ``ladder`` is a checkpoint of a kind that can
    be evaluated (a :class:`CheckpointError` naming the directory before any trial runs)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--model", action="append", default=[])
    known, _ = pre.parse_known_args(argv)
    if not known.model:
        return
    from hapticwam.policy.base import LOADERS
    from hapticwam.train.checkpoint import read_checkpoint_config
    for value in known.model:
        if "=" in value:
            read_checkpoint_config(value.split("=", 1)[1], expected_kind=tuple(LOADERS))


def _run(argv: list[str]) -> int:
    if argv and argv[0] in PASSTHROUGH:          # these parse their own arguments
        import importlib
        os.environ.setdefault("MUJOCO_GL", "egl")
        _check_profile_option(argv[1:])
        if argv[0] in ("evaluate", "ladder"):
            _check_model_options(argv[1:])
        return int(importlib.import_module(PASSTHROUGH[argv[0]]).main(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    return int(args.fn(args) or 0)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and not argv[0].startswith("-") else None
    try:
        with _argparse_raises():
            return _run(argv)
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


if __name__ == "__main__":
    sys.exit(main())
