"""Command line: ``fishflow run | status | sweep | dag | export | gc | synth``."""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from ..engine import run as engine
from ..errors import FishflowError, io_cause
from .exports import cmd_dag, cmd_export, write_csv
from .runs import cmd_run, cmd_sweep
from .setup import _common, _setup

__all__ = ["main"]


def cmd_status(args):
    flow, files, params, store = _setup(args, store="r")
    instances = engine.plan(flow, params, args.tasks or None)
    for tid, why in engine.status(store, instances):
        print(f"{tid:<16} {'up to date' if why is None else 'stale':<11} {instances[tid].key[:10]}"
              f"{'  (' + why + ')' if why else ''}")
    return 0


def cmd_gc(args):
    if args.keep < 0:
        raise FishflowError(f"--keep {args.keep}: give the number of recent runs to keep, 0 or more")
    _, _, _, store = _setup(args, store="a")
    removed = store.gc(keep_runs=args.keep)
    for r in removed:
        print(f"removed {r}")
    print(f"gc: {len(removed)} entries removed")
    return 0


def cmd_play(args):
    from .player import serve
    from .world import load_world

    flow, _, params, store = _setup(args, store="e")
    serve(load_world(store, flow, params), host=args.host, port=args.port)  # it keeps gc off what it loads
    return 0


def cmd_report(args):
    from .report import build_report, build_sweep_report

    flow, _, _, store = _setup(args, store="a")
    if args.sweep:
        path = build_sweep_report(store, args.sweep, flow)
    else:
        runs = store.runs()
        if args.run:
            runs = [r for r in runs if r.get("run") == args.run]
            if not runs:
                raise FishflowError(f"no run '{args.run}' in {store.url_root}/runs")
        runs = [r for r in runs if r.get("command") == "run"]
        if not runs:
            raise FishflowError(f"no run recorded in {store.url_root}/runs: run 'fishflow run' first")
        with store.reading([(t["id"], t["key"]) for t in runs[-1].get("tasks", []) if t.get("key")], "report"):
            path = build_report(store, runs[-1], flow)
    print(f"report: {path}")
    return 0


def cmd_synth(args):
    from ..core import swimming, synthetic
    from ..io.video import VideoWriter

    try:
        traj = swimming.simulate(args.frames, width=args.width, height=args.height, seed=args.seed,
                                  fish_length=args.fish_length, rest_fraction=args.rest_fraction)
    except ValueError as e:  # a tank too small for the fish, a rest fraction out of [0, 1)
        raise FishflowError(f"synth: {e}") from None
    with VideoWriter(args.out, 25.0, (args.width, args.height)) as w:
        for s in range(0, args.frames, 64):
            frames, _ = synthetic.render(traj, s, min(args.frames, s + 64), color=args.color, seed=args.seed)
            for f in frames:
                w.write(f)
    truth = Path(args.out).with_suffix(".truth.csv")
    write_csv(synthetic.truth_table(traj), truth)
    print(f"wrote {args.out} and {truth}")
    return 0


def _bounded(kind, lo, *, above=False):
    """An argparse type: a ``kind`` (int or float) of at least ``lo`` (more than ``lo``, with ``above``)."""
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") \
                from None
        if v < lo or (above and v == lo):
            raise argparse.ArgumentTypeError(f"{v} is {'not above' if above else 'less than'} {lo}")
        return v
    return parse


def _port(text):
    v = _bounded(int, 0)(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a port (0-65535; 0 = any free port)")
    return v


def _synthetic_colors():
    from ..core.synthetic import COLORS

    return list(COLORS)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``fishflow gc: error: argument --keep: ... (see fishflow gc --help)``."""

    def error(self, message):
        prog = self.prog
        # arguments a command does not take are reported by the top parser: point at that command's help
        argv = self.argv if getattr(self, "argv", None) is not None else sys.argv[1:]
        cmd = argv[0] if argv else ""
        if prog == "fishflow" and message.startswith("unrecognized arguments") and cmd in getattr(self, "commands", ()):
            prog = f"fishflow {cmd}"
        self.exit(2, f"{prog}: error: {message} (see {prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="fishflow", description="Video-based fish animation (Lee & Chen 2003) "
                                 "as a YAML DAG of tasks on dask over a zarr store.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="run the flow (or up to the named tasks)")
    p.add_argument("tasks", nargs="*", metavar="TASK")
    _common(p)
    p.add_argument("--no-one-pass", dest="one_pass", action="store_false",
                   help="run every task on its own: by default, where a run computes source, background and "
                        "segment, they take one pass over the frames (segmented as they are decoded; the same "
                        "outputs)")
    p.add_argument("--one-at-a-time", dest="side_by_side", action="store_false",
                   help="run the tasks one after another (each task's logged CPU seconds are then its own): by "
                        "default, tasks that do not depend on each other run side by side on the cluster")
    p.set_defaults(fn=cmd_run)
    p = sub.add_parser("status", help="each task up to date or stale, and why")
    p.add_argument("tasks", nargs="*", metavar="TASK")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_status)
    p = sub.add_parser("sweep", help="run the cartesian product of -S key=v1,v2,... as one plan")
    p.add_argument("tasks", nargs="*", metavar="TASK")
    _common(p)
    p.add_argument("--no-one-pass", dest="one_pass", action="store_false",
                   help="run every task on its own (see fishflow run --help)")
    p.set_defaults(fn=cmd_sweep)
    p = sub.add_parser("dag", help="the task graph as text, or a PNG with --png")
    p.add_argument("--png", metavar="FILE")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_dag)
    p = sub.add_parser("export", help="a task output to a file: tables to CSV, arrays to .npy, "
                                         "colour frames to .mp4 or .avi; 'bundle' writes a folder for game "
                                         "engines and web pages")
    p.add_argument("name", metavar="TASK[.OUTPUT]")
    p.add_argument("--out", required=True, metavar="FILE")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists (a bundle: replace the folder)")
    p.add_argument("--run", metavar="ID", help="export what this run made (default: the latest run that made it, "
                                               "when no -S/--params are given)")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_export)
    p = sub.add_parser("gc", help="remove store entries that no recent run refers to")
    p.add_argument("--keep", type=int, default=5, help="recent runs whose entries are kept (default 5)")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_gc)
    p = sub.add_parser("play", help="serve the interactive player for a finished run (127.0.0.1)")
    p.add_argument("--port", type=_port, default=8765, help="port (default 8765; 0 = any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, this machine only)")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_play)
    p = sub.add_parser("report", help="write the HTML report of the last run (or --run ID, --sweep ID)")
    p.add_argument("--run", metavar="ID")
    p.add_argument("--sweep", metavar="ID")
    _common(p, scheduler=False)
    p.set_defaults(fn=cmd_report)
    p = sub.add_parser("synth", help="write the built-in synthetic clip to a video file (+ truth CSV)")
    p.add_argument("--out", required=True, metavar="FILE", help="the clip: .avi (MJPG) or .mp4 (mp4v); the "
                   "ground truth goes beside it as FILE.truth.csv")
    p.add_argument("--frames", type=_bounded(int, 1), default=600, help="frames (default 600, at 25 fps)")
    p.add_argument("--width", type=_bounded(int, 16), default=640, help="tank width, px (default 640)")
    p.add_argument("--height", type=_bounded(int, 16), default=480, help="tank height, px (default 480)")
    p.add_argument("--seed", type=_bounded(int, 0), default=0, help="random seed of the swim and the tank")
    p.add_argument("--color", default="dark", choices=_synthetic_colors(), help="the fish (default dark)")
    p.add_argument("--fish-length", type=_bounded(float, 0, above=True), default=None,
                   help="body length, px (default: in proportion to the tank)")
    p.add_argument("--rest-fraction", type=_bounded(float, 0), default=0.0,
                   help="share of the time the fish rests, in bouts of 2-5 s, below 1 (default 0: never)")
    p.set_defaults(fn=cmd_synth)
    ap.commands = tuple(sub.choices)  # for _Parser.error: a command's own --help
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    ap.argv = list(argv) if argv is not None else None  # what _Parser.error names the command from
    args = ap.parse_args(argv)
    from ..runtime.cluster import keep_big_arrays_on_the_heap

    keep_big_arrays_on_the_heap()  # the sync and threads schedulers run tasks in this process
    try:
        return args.fn(args)
    except FishflowError as e:
        print(f"fishflow: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of our output went away (``fishflow status | head``): the usual
        with contextlib.suppress(OSError):  # exit status of a command whose pipe closed, and no message
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as e:
        cause = io_cause(e)
        if cause is None:
            raise  # a bug: the traceback is for us
        print(f"fishflow: error: I/O error: {engine.format_exception(cause)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fishflow: interrupted", file=sys.stderr, flush=True)
        return 130


def console():
    """The ``fishflow`` command (and ``python -m fishflow``)."""
    code = main()
    if code == 130:
        # what finished is committed and the rest is cleaned up; a cluster interrupted while it started
        # would still complain from distributed's exit hooks: that noise is not for the user
        sys.stderr = open(os.devnull, "w")
    sys.exit(code)


if __name__ == "__main__":
    console()
