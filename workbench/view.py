"""``hapticwam view``: the rig in a browser, live under a policy or replaying a recorded episode.

    hapticwam view                               live, the shipped student (else the scripted expert)
    hapticwam view --policy runs/teacher         live, another teacher / student / dp checkpoint
    hapticwam view --policy expert --task egg --seed 7
    hapticwam view --replay data_samples/dataset/episodes/egg_nominal_01000.npz
    hapticwam view --replay runs/eval/trials/student__intact__waffles__101.npz   with its .records.json
    hapticwam view --seconds 30 --port 8090      stop by itself after 30 s

The Viser server listens on 127.0.0.1 only (``--host`` to change; ``--port``, default 8080; a busy
port falls back to the next free one) and its URL is printed.  It runs until Ctrl-C or ``--seconds`` and the server
is stopped on the way out -- also at interpreter exit (``atexit``).  Live trials run at 10 Hz
wall-clock; a finished trial restarts on the next seed.  The Viser GUI has "pause" and
"reset trial" controls (live) or a time slider and "play" (replay).  An evaluation trial replays
with the replan records beside it (``<stem>.records.json``): the predicted package and candidate
chunks of the latest replan at each moment (:mod:`workbench.replay`).
"""
from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import socket
import sys
import threading
import time
from pathlib import Path

import viser

from hapticwam.data import schema

CHECKPOINTS = Path(__file__).resolve().parents[1] / "data_samples" / "checkpoints"
DEFAULT_PORT = 8080
DEFAULT_HOST = "127.0.0.1"      # every Viser server listens on this machine only unless asked otherwise
_stopped: set[int] = set()
_stop_lock = threading.Lock()


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


@contextlib.contextmanager
def quiet_viser():
    """Silence Viser's own messages while the block runs.

    A server started with ``verbose=False`` still prints its URL table when it starts and "(viser) Server
    stopped" when its thread ends (viser 1.1: ``rich.print`` to rich's global console, which in a
    Jupyter kernel becomes an output of the running cell).  Both go through that console, so it is
    made quiet for the block; ``stop()`` joins the server thread, so its message falls inside."""
    import rich
    console = rich.get_console()
    was = console.quiet
    console.quiet = True
    try:
        yield
    finally:
        console.quiet = was


def stop_server(server: viser.ViserServer) -> None:
    """``server.stop()`` once (later calls, e.g. the atexit hook after a clean exit, do nothing),
    without Viser's "Server stopped" message."""
    with _stop_lock:
        if id(server) in _stopped:
            return
        _stopped.add(id(server))
    with quiet_viser():
        server.stop()


def start_server(port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, log=print) -> viser.ViserServer:
    """A Viser server on ``host``; a busy ``port`` falls back to the next free one (port 0: any
    free port).  Stopped at interpreter exit unless stopped before (:func:`stop_server`).  Viser's
    banner is not printed (:func:`quiet_viser`): callers print :func:`server_url` where they want it."""
    busy = port != 0 and not port_is_free(port, host)
    with quiet_viser():
        server = viser.ViserServer(host=host, port=port, verbose=False)
    atexit.register(stop_server, server)
    if busy and log is not None:
        log(f"hapticwam view: port {port} is busy; using port {server.get_port()}")
    return server


def server_url(server: viser.ViserServer) -> str:
    host = server.get_host()
    host = "localhost" if host in ("0.0.0.0", "127.0.0.1", "::") else host
    return f"http://{host}:{server.get_port()}"


def default_policy(spec: str | None, checkpoints: Path = CHECKPOINTS):
    """``(policy for LiveSession, description)``: ``spec`` ("expert" or a checkpoint directory), else
    the shipped student when ``checkpoints/student`` holds one, else the scripted expert."""
    from workbench.live import describe_policy, resolve_policy
    if spec is not None:
        policy = resolve_policy(spec)
        return policy, describe_policy(policy)
    student = Path(checkpoints) / "student"
    if (student / "config.json").is_file():
        try:
            policy = resolve_policy(student)
            return policy, f"the shipped student ({student})"
        except Exception as e:                       # a half-written or incompatible checkpoint
            return "expert", f"the scripted expert (the shipped student at {student} did not load: {e})"
    return "expert", f"the scripted expert (no shipped student at {student})"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hapticwam view", description=__doc__.split("\n\n")[0])
    p.add_argument("--replay", metavar="PATH", help="a recorded episode / evaluation trial .npz to replay")
    p.add_argument("--policy", metavar="DIR", help="'expert' or a teacher / student / dp checkpoint directory "
                   "(default: data_samples/checkpoints/student if present, else the scripted expert)")
    p.add_argument("--task", default="waffles", choices=schema.TASKS)
    p.add_argument("--seed", type=int, default=101)
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"interface to listen on (default {DEFAULT_HOST}: this machine only; 0.0.0.0: every one)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    p.add_argument("--profile", default=os.environ.get("HAPTICWAM_PROFILE", "quick"),
                   help="experiment profile whose SimConfig runs the rig")
    return p


def _live(server, args, deadline, policy, label: str) -> None:
    from workbench.live import LiveSession
    print(f"hapticwam view: live {args.task} seed {args.seed} with {label}", flush=True)
    session = LiveSession(server, args.task, args.seed, policy, profile=args.profile)
    pause = server.gui.add_checkbox("pause", initial_value=False)
    reset = server.gui.add_button("reset trial")
    wants_reset = threading.Event()
    reset.on_click(lambda _: wants_reset.set())
    try:
        while deadline is None or time.monotonic() < deadline:
            started = time.monotonic()
            if wants_reset.is_set():
                wants_reset.clear()
                session.reset(session.seed)
            elif session.done:
                time.sleep(1.0)
                session.reset(session.seed + 1)
            elif not pause.value:
                session.step()
            wait = 0.1 - (time.monotonic() - started)                   # 10 Hz wall-clock
            if deadline is not None:
                wait = min(wait, deadline - time.monotonic())
            time.sleep(max(0.0, wait))
    finally:
        session.close()


def _replay(server, args, deadline) -> None:
    from workbench.replay import ReplaySession
    session = ReplaySession(server, args.replay)
    print(f"hapticwam view: replaying {args.replay} ({session.task}, {session.duration:.1f} s)", flush=True)
    try:
        session.play(seconds=None if deadline is None else max(0.0, deadline - time.monotonic()), loop=True)
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.replay is not None and not Path(args.replay).is_file():
        print(f"hapticwam view: --replay {args.replay}: no such file", file=sys.stderr)
        return 2
    live = None
    if args.replay is None:
        live = default_policy(args.policy)             # a bad checkpoint fails before the server starts
    server = start_server(args.port, args.host)
    print(f"hapticwam view: open {server_url(server)}", flush=True)
    deadline = time.monotonic() + args.seconds if args.seconds > 0 else None
    try:
        if live is None:
            _replay(server, args, deadline)
        else:
            _live(server, args, deadline, *live)
    except KeyboardInterrupt:
        print("hapticwam view: interrupted", flush=True)
    finally:
        stop_server(server)
    print("hapticwam view: server stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
