"""What every command starts from: the flow, the parameter files, the store and the runner."""
from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path

from ..engine.flow import load_flow
from ..engine.params import load_params, parse_override
from ..store import open_store

DEFAULTS = Path(__file__).resolve().parents[1] / "defaults"  # the flow and params shipped in the package


def _default(rel: str) -> str:
    """The current folder's ``params.yaml`` or ``flows/fish.yaml`` where it has one (a checkout, a project of
    one's own), else the one that comes with fishflow."""
    here = Path.cwd() / rel
    return str(here if here.exists() else DEFAULTS / Path(rel).name)


def _common(p: argparse.ArgumentParser, scheduler=True):
    p.add_argument("-S", dest="set", action="append", default=[], metavar="KEY=VALUE",
                   help="set a parameter, e.g. -S segment.threshold=30 (the value is read as YAML)")
    p.add_argument("--params", action="append", default=None, metavar="FILE",
                   help="parameter file(s); later ones override earlier ones (default: params.yaml)")
    p.add_argument("--flow", default=None, metavar="FILE", help="flow file (default: flows/fish.yaml)")
    p.add_argument("--store", default=None, metavar="PATH|URL",
                   help="store location: a path, or an fsspec URL every worker can reach such as "
                        "s3://bucket/store (default: ./store, or $FISHFLOW_STORE)")
    if scheduler:
        p.add_argument("--scheduler", default="local", metavar="ADDR",
                       help="'local' (a LocalCluster sized to the machine), 'threads', 'sync', or the "
                            "address of a running dask scheduler (tcp://host:port)")
        p.add_argument("--dashboard", action="store_true", help="serve and print the dask dashboard link")


def _setup(args, overrides=None, store="w"):
    """Flow, parameter files, parameters and the store (opened with ``store`` as its mode; None: not
    yet, see :func:`_store`): bad input is reported before the store is touched."""
    import fishflow.tasks  # noqa: F401  (registers the tasks)

    if getattr(args, "scheduler", None) is not None:
        from ..runtime.cluster import check_scheduler

        check_scheduler(args.scheduler)  # a mistyped name is reported before the store is touched

    flow = load_flow(args.flow or _default("flows/fish.yaml"))
    files = args.params or [_default("params.yaml")]
    if args.params and Path(_default("params.yaml")).exists() and _default("params.yaml") not in files:
        files = [_default("params.yaml")] + files
    ov = overrides if overrides is not None else [parse_override(s) for s in args.set]
    params = load_params(files, ov)
    return flow, files, params, None if store is None else _store(args, store)


def _store(args, mode="w"):
    return open_store(args.store or os.environ.get("FISHFLOW_STORE") or "store", mode)


def _connect(args, progress=True):
    from ..runtime.cluster import connect

    return connect(args.scheduler, dashboard=args.dashboard, progress=progress, preload=("fishflow.tasks",))


def _runner_for(args, idle, progress=True):
    """The dask connection, or none when ``idle`` (nothing to compute: a run with nothing stale answers
    from the store without starting or reaching a cluster)."""
    from ..runtime.cluster import Runner

    return contextlib.nullcontext(Runner(None, "sync", progress=False)) if idle else _connect(args, progress=progress)
