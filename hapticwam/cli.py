"""The ``hapticwam`` command.

    hapticwam collect   --task {waffles,carton,egg,all} --nominal N --failures M --seed S --out DIR [--workers W]
    hapticwam validate  DIR
    hapticwam study     {expert,touch} [--tasks ...] [--seeds A-B] [--json FILE] [--set sim.physics=touch]
    hapticwam tour      [--out DIR]            rig pictures: scene, tactile modalities, a grasp
    hapticwam pretrain  --data DIR --out DIR [--resume]
    hapticwam train-teacher --data DIR --backbone DIR --out DIR [--resume] [--finetune-from DIR] [--locator DIR]
    hapticwam train-locator --data DIR --out DIR
    hapticwam train-readout --model DIR --data DIR --out DIR [--hidden-pcs K] [--close-windows N] [--rollouts DIR ... [--relabel-grip]] [--refit] [--touch]   a WAM's action readout
    hapticwam distill   --teacher DIR --data DIR [--rollouts DIR ...] --out DIR [--resume] [--action-only]
    hapticwam train-dp  --data DIR --out DIR [--resume]
    hapticwam rollout   --policy DIR --task T --seeds A-B --out DIR [--candidates K] [--flow-steps N] [--zero-contact]
                        [--zero-acc] [--no-veto] [--seed S] [--episode-seconds S]
    hapticwam report    DIR [--out DIR]
    hapticwam evaluate  --model NAME=DIR ... [--tasks ...] [--seeds A-B] --out DIR [--workers N] [--video]
                        [--conditions ...] [--episode-seconds S] [--policy FIELD=VALUE ...]
    hapticwam ablate    --student DIR --out DIR [--data DIR] [--starts N] [--probe-only] [--workers N]
    hapticwam ladder    --data DIR --out DIR [--model NAME=DIR ...] [--seeds A-B] [--rungs ...]   the learning ladder
    hapticwam experiments --out DIR [--model ROLE=DIR ...] [--from RUN] [--seeds A-B]   the paper's experiments, n = 50 per task
    hapticwam view      [--replay PATH] [--policy DIR] [--port N]   (the UI lives in workbench/)
    hapticwam quickstart [--out DIR]          the README's main job

Every command but validate, report and view takes ``--profile P`` (ci, quick, standard or
paper; default ``$HAPTICWAM_PROFILE`` or quick) and ``--set SECTION.FIELD=VALUE`` (repeat; e.g.
``--set model.lora_rank=8``, ``--set policy.veto=false``): the experiment config is resolved once
(:func:`hapticwam.cliargs.resolve_config`) and passed to the stage as ``config=``; the stage's run
directory records it.  Each sub-command registers its parser and a ``run(args)``
(:data:`COMMANDS`); ``hapticwam`` is the one way to run them.

Every long command shows a progress bar; output directories are written atomically and
can be resumed.

Errors: a bad argument, dataset, episode, checkpoint or trials table (argparse's errors and
every :class:`hapticwam.errors.WorkbenchError`) is printed as one line on stderr naming the
argument or file and what was expected, and the command exits with status 2; Ctrl-C exits
with 130; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from hapticwam.cliargs import (add_config_args, count, guarded, profile_name, resolve_config, seed_range,
                               task_list, training_parser)
from hapticwam.errors import UsageError


def _profile(name: str | None):
    """The :class:`~hapticwam.configs.ExperimentConfig` of ``--profile`` (or ``$HAPTICWAM_PROFILE``, or quick)."""
    from hapticwam.configs import get_profile
    return get_profile(profile_name(name))


# --- the sub-commands implemented here: add_<name>(sub) registers the parser, cmd_<name>(args) runs it

def add_collect(sub):
    c = sub.add_parser("collect", help="collect scripted-expert demonstrations")
    c.add_argument("--task", default="all", help="waffles, carton, egg, a comma list, or all")
    c.add_argument("--nominal", type=count(0), required=True, help="nominal demonstrations per task")
    c.add_argument("--failures", type=count(0), default=0, help="deliberate failures per task")
    c.add_argument("--seed", type=count(0), default=0)
    c.add_argument("--out", required=True)
    c.add_argument("--workers", type=count(1), default=None, help="processes (default: the profile's collect.workers)")
    add_config_args(c)
    return c


def cmd_collect(args) -> int:
    from hapticwam.sim.collect import collect, outcome_table
    cfg = resolve_config(args)
    workers = args.workers if args.workers is not None else cfg.collect.workers
    t0 = time.time()
    manifest = collect(args.out, task_list(args.task), args.nominal, args.failures, args.seed, workers, cfg,
                       command=["hapticwam", *args.argv])
    n = len(manifest["episodes"])
    print(outcome_table(manifest))
    print(f"{n} episodes in {args.out} ({time.time() - t0:.0f} s); manifest: {Path(args.out) / 'manifest.json'}")
    return 0


def add_study(sub):
    s = sub.add_parser("study", help="measure the rig: expert success, touch-matters, does the pinch tell the grip")
    s.add_argument("what", choices=["expert", "touch", "pinch"])
    s.add_argument("--tasks", default="all")
    s.add_argument("--seeds", default="101-120", help="test starts, A-B or a comma list (default 101-120)")
    s.add_argument("--calib-seeds", default="1-10",
                   help="touch: the starts the fixed image-chosen grip is tuned on (default 1-10; not in --seeds)")
    s.add_argument("--workers", type=count(1), default=2)
    s.add_argument("--data", action="append", default=[], metavar="[LABEL=]DIR",
                   help="pinch: a dataset (demonstrations or hapticwam rollout output); repeat to compare")
    s.add_argument("--csv", default=None, help="pinch: write the per-episode pinches here")
    s.add_argument("--plot", default=None, help="pinch: write the scatter plot (PNG) here")
    s.add_argument("--json", default=None)
    add_config_args(s)
    return s


def _study_pinch(args) -> list[dict]:
    """``hapticwam study pinch``: hapticwam.eval.pinch_signal on every ``--data``."""
    from hapticwam.eval import pinch_signal as ps
    if not args.data:
        raise UsageError("study pinch: give at least one --data [LABEL=]DIR (demonstrations or rollouts)")
    dirs = {}
    for v in args.data:
        label, _, d = v.rpartition("=")
        label = label or Path(d).name
        if not (Path(d) / "manifest.json").is_file():
            raise UsageError(f"--data {v!r}: {Path(d) / 'manifest.json'} not found; expected a dataset directory")
        if label in dirs:
            raise UsageError(f"--data {v!r}: the label {label!r} is given twice")
        dirs[label] = d
    pinches = {label: ps.episode_pinches(d) for label, d in dirs.items()}
    rows = ps.pinch_table(pinches)
    print(f"{'data':>24} {'task':>8} {'episodes':>8} {'closing mm/s':>12} " + " ".join(f"{'r, tick ' + str(k):>9}"
                                                                                       for k in ps.TICKS)
          + f" {'touch gap mm':>12} {'yaw err deg':>11} {'press lag':>9}")
    for r in rows:
        corr = " ".join(f"{'n/a' if r[f'corr_tick{k}'] is None else format(r[f'corr_tick{k}'], '.2f'):>9}"
                        for k in ps.TICKS)
        meet = " ".join(f"{'n/a' if r[k] is None else format(r[k], '.1f'):>{w}}"
                        for k, w in zip(ps.MEET_KEYS, (12, 11, 9)))
        print(f"{r['data']:>24} {r['task']:>8} {r['episodes']:>8} {r['closing_mm_s']:>12.1f} {corr} {meet}")
    if args.csv:
        print(f"wrote {ps.write_pinches_csv(pinches, args.csv)}")
    if args.plot:
        fig = ps.plot_pinch_signal(pinches)
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return rows


def cmd_study(args) -> int:
    from hapticwam.sim import studies
    tasks = task_list(args.tasks, "--tasks")
    sim = resolve_config(args).sim
    if args.what == "pinch":
        res = _study_pinch(args)
    elif args.what == "expert":
        seeds = seed_range(args.seeds)
        res = [studies.expert_success(t, seeds, workers=args.workers, sim=sim) for t in tasks]
        for r in res:
            print(f"{r['task']:<8} expert placed {r['successes']}/{r['trials']} "
                  f"({100 * r['success_rate']:.0f} %) on seeds {seeds[0]}-{seeds[-1]} (physics {sim.physics!r})")
    else:
        seeds = seed_range(args.seeds)
        calib = seed_range(args.calib_seeds, "--calib-seeds")
        shared = sorted(set(seeds) & set(calib))
        if shared:
            raise UsageError(f"--calib-seeds {args.calib_seeds!r}: shares seeds {shared} with --seeds {args.seeds!r}; "
                             f"the fixed grip is tuned on calibration seeds and tested on others")
        res = [studies.touch_matters(t, calib_seeds=calib, test_seeds=seeds, workers=args.workers, sim=sim)
               for t in tasks]
        print(studies.summarize_touch(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
        print(f"wrote {args.json}")
    return 0


def _out_parser(sub, name: str, help: str, out: str) -> argparse.ArgumentParser:
    """A command with only ``--out`` (default ``out``) and ``--profile`` / ``--set``."""
    p = sub.add_parser(name, help=help)
    p.add_argument("--out", default=out, help=f"output directory (default {out})")
    add_config_args(p)
    return p


def add_tour(sub):
    return _out_parser(sub, "tour", "pictures of the rig and its tactile modalities", "runs/tour")


def cmd_tour(args) -> int:
    from hapticwam.sim.tour import write_tour
    for p in write_tour(args.out, resolve_config(args)):
        print(p)
    return 0


def _print_report(report: dict) -> int:
    """A training command's end: its report as JSON on stdout, exit status 0."""
    print(json.dumps(report, indent=1, default=str))
    return 0


def add_pretrain(sub):
    return training_parser(sub, "pretrain", "pretrain the frozen VAE and video backbone", out="backbone directory")


def cmd_pretrain(args) -> int:
    from hapticwam.train.pretrain import pretrain
    report = pretrain(args.data, args.out, config=resolve_config(args), resume=args.resume)
    return _print_report(report)


def add_train_teacher(sub):
    tt = training_parser(sub, "train-teacher", "train the tactile teacher", out="teacher checkpoint directory",
                         inputs=(("--data", "dataset directory"), ("--backbone", "pretrained backbone (pretrain)")))
    tt.add_argument("--finetune-from", default=None, help="teacher checkpoint to fine-tune (sim/rollout stage)")
    tt.add_argument("--locator", default=None,
                    help="trained object locator (train-locator) for a profile whose model has object_locator")
    return tt


def cmd_train_teacher(args) -> int:
    from hapticwam.train.teacher import train_teacher
    report = train_teacher(args.data, args.backbone, args.out, config=resolve_config(args),
                           resume=args.resume, finetune_from=args.finetune_from, locator_dir=args.locator)
    return _print_report(report)


def add_train_locator(sub):
    return training_parser(sub, "train-locator", "train the object locator (scene image -> object position)",
                           out="locator checkpoint directory", resume=False)


def cmd_train_locator(args) -> int:
    from hapticwam.train.locator import train_locator
    report = train_locator(args.data, args.out, resolve_config(args).locator)
    return _print_report(report)


def add_train_readout(sub):
    rd = training_parser(sub, "train-readout", "fit a frozen teacher's or student's action readout (beyond the paper)",
                         inputs=(("--model", "teacher or student checkpoint"), ("--data", "dataset directory")),
                         out="the WAM with its readout (a checkpoint of the same kind)", resume=False)
    rd.add_argument("--hidden-pcs", type=count(0), default=8,
                    help="principal components of the pooled DiT hidden states it reads (0: the state alone)")
    rd.add_argument("--close-windows", type=count(0), default=None,
                    help="extra windows per demonstration around its closing (default: readout.close_windows, 0)")
    rd.add_argument("--rollouts", nargs="+", default=(), metavar="DIR",
                    help="datasets of hapticwam rollout whose successful episodes join the training windows "
                         "(the paper's data loop)")
    rd.add_argument("--relabel-grip", action="store_true",
                    help="DAgger on the grip: every --rollouts episode joins, failed ones too, its grip rows "
                         "relabelled by the scripted expert's force rule (readout.relabel_rollouts; beyond the paper)")
    rd.add_argument("--refit", action="store_true",
                    help="--model may carry a readout already (a shipped teacher or student): replace it")
    rd.add_argument("--touch", action="store_true",
                    help="it also reads touch: ACC's contact-package summary and, for a teacher, the measured contact state")
    return rd


def cmd_train_readout(args) -> int:
    from hapticwam.models.readout import ReadoutConfig
    from hapticwam.train.readout import train_readout
    config = resolve_config(args)
    if args.close_windows is not None:
        config = config.replace("readout", close_windows=args.close_windows)
    if args.relabel_grip:
        config = config.replace("readout", relabel_rollouts=True)
    report = train_readout(args.model, args.data, args.out, config=config,
                           cfg=ReadoutConfig(hidden_pcs=args.hidden_pcs, touch=args.touch), rollouts=args.rollouts,
                           refit=args.refit)
    return _print_report(report)


def add_train_dp(sub):
    return training_parser(sub, "train-dp", "train the Diffusion Policy baseline (nominal demonstrations only)",
                           out="Diffusion Policy checkpoint directory")


def cmd_train_dp(args) -> int:
    from hapticwam.train.dp import train_dp
    report = train_dp(args.data, args.out, config=resolve_config(args), resume=args.resume)
    return _print_report(report)


def add_quickstart(sub):
    return _out_parser(sub, "quickstart", "the main job on the quick profile", "runs/quickstart")


def cmd_quickstart(args) -> int:
    from hapticwam.quickstart import quickstart
    return quickstart(args.out, config=resolve_config(args))


# every sub-command, in --help order: (add_parser, run) here, or the module whose add_parser(sub) / run(args)
# register it (hapticwam.bench's pattern); "view" is the UI's own parser (workbench.view.main(argv))
COMMANDS = {
    "collect": (add_collect, cmd_collect),
    "validate": "hapticwam.data.validate",
    "study": (add_study, cmd_study),
    "tour": (add_tour, cmd_tour),
    "pretrain": (add_pretrain, cmd_pretrain),
    "train-teacher": (add_train_teacher, cmd_train_teacher),
    "train-locator": (add_train_locator, cmd_train_locator),
    "train-readout": (add_train_readout, cmd_train_readout),
    "distill": "hapticwam.train.distill",
    "train-dp": (add_train_dp, cmd_train_dp),
    "rollout": "hapticwam.policy.rollout",
    "report": "hapticwam.eval.report",
    "evaluate": "hapticwam.eval.protocol",
    "ablate": "hapticwam.eval.ablate",
    "ladder": "hapticwam.eval.ladder",
    "experiments": "hapticwam.eval.experiments",
    "view": None,
    "quickstart": (add_quickstart, cmd_quickstart),
}
PASSTHROUGH = {"view": "workbench.view"}        # parses its own arguments


def _register(sub, name: str) -> None:
    entry = COMMANDS[name]
    if entry is None:
        sp = sub.add_parser(name, help="Viser 3D view of the rig (live or replay); prints the URL", add_help=False)
        sp.add_argument("rest", nargs=argparse.REMAINDER)
        return
    if isinstance(entry, str):
        import importlib
        mod = importlib.import_module(entry)
        entry = (mod.add_parser, mod.run)
    add, run = entry
    add(sub).set_defaults(run=run)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``hapticwam`` parser; with ``command`` (a known one), only that sub-command's parser is
    built, so a command imports only its own module."""
    p = argparse.ArgumentParser(prog="hapticwam", description="HapticWAM workbench")
    sub = p.add_subparsers(dest="command", required=True)
    for name in ([command] if command in COMMANDS else COMMANDS):
        _register(sub, name)
    return p


def _run(argv: list[str]) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    if argv and argv[0] in PASSTHROUGH:          # parses its own arguments
        import importlib
        return int(importlib.import_module(PASSTHROUGH[argv[0]]).main(argv[1:]) or 0)
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    args.argv = argv                             # the command line, for the run records
    return int(args.run(args) or 0)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and not argv[0].startswith("-") else None
    return guarded(command, lambda: _run(argv))


if __name__ == "__main__":
    sys.exit(main())
