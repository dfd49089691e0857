"""The registered tasks a flow file may name. Nothing else can be run from a flow file."""
from __future__ import annotations

import hashlib
import inspect
import sys
from dataclasses import dataclass, field
from types import ModuleType
from typing import Callable

__all__ = ["TaskSpec", "TASKS", "task", "Fusion", "FUSIONS", "fusion", "code_fingerprint"]


@dataclass(frozen=True)
class TaskSpec:
    """A registered task: its function, named inputs and outputs, the params sections it may read.

    ``outputs`` maps each output name to its kind: ``array`` (zarr array), ``frames`` (zarr array chunked
    along t), ``symmetric`` (a square zarr array stored as its chunks above the diagonal and the lower
    triangle of each diagonal chunk, loaded whole by ``store.read_symmetric``), ``table`` (dict of
    columns), ``png`` (image bytes), ``json``.
    ``stages`` are the pure modules it calls; their source is part of the code fingerprint.
    ``fingerprint`` optionally maps the task's params to extra key material (an input file's content).
    ``key_params`` optionally drops declared params that cannot affect this run's outputs (given all
    declared values, returns the ones to key on), so changing them leaves the task cached.
    """

    name: str
    fn: Callable
    inputs: tuple
    outputs: dict
    sections: tuple
    stages: tuple = ()
    fingerprint: Callable | None = None
    doc: str = field(default="", compare=False)
    key_params: Callable | None = None


TASKS: dict[str, TaskSpec] = {}


def task(name, *, inputs=(), outputs, sections=(), stages=(), fingerprint=None, key_params=None):
    """Register ``fn(ctx, **inputs)`` as the task ``name``."""

    def deco(fn):
        TASKS[name] = TaskSpec(name, fn, tuple(inputs), dict(outputs), tuple(sections), tuple(stages),
                               fingerprint, (fn.__doc__ or "").strip().split("\n")[0], key_params)
        return fn

    return deco


@dataclass(frozen=True)
class Fusion:
    """Registered tasks that can run as one pass when a run computes all of them.

    ``runs`` is a chain of registered task names: each one after the first reads only the outputs of
    those before it. ``fn(contexts)`` gets one engine ``Context`` per task (in chain order), each with
    its own staging output, and returns how many of the leading tasks it finished: their outputs are
    committed in order, as each task's own run would commit them (same keys, same outputs), and the
    engine runs the rest the usual way. A fusion may finish none (it declines: the run goes on as if it
    did not exist), so it never has to handle a case the tasks themselves handle.
    """

    runs: tuple
    fn: Callable


FUSIONS: list[Fusion] = []


def fusion(*runs):
    """Register ``fn(contexts) -> int`` as a one-pass way to run the chain of tasks ``runs``."""

    def deco(fn):
        FUSIONS.append(Fusion(tuple(runs), fn))
        return fn

    return deco


def _fishflow_modules(roots) -> list[ModuleType]:
    """``roots`` and every fishflow module they reach through their globals (imports, functions, classes)."""
    seen: dict[str, ModuleType] = {}
    todo = [sys.modules[r] if isinstance(r, str) else r for r in roots]
    while todo:
        mod = todo.pop()
        if mod.__name__ in seen:
            continue
        seen[mod.__name__] = mod
        for v in vars(mod).values():
            name = v.__name__ if isinstance(v, ModuleType) else getattr(v, "__module__", None)
            if isinstance(name, str) and name.split(".")[0] == "fishflow" and name in sys.modules:
                todo.append(sys.modules[name])
    # The engine's own machinery is versioned by SCHEMA_VERSION, not by its source.
    skip = {"fishflow.registry", "fishflow.engine", "fishflow.errors", "fishflow.params", "fishflow.flow",
            "fishflow.store", "fishflow.daskutil", "fishflow.cli"}
    return [seen[k] for k in sorted(seen) if k not in skip]


def code_fingerprint(spec: TaskSpec) -> str:
    """Hash of the source of the task's module, its declared stage modules, and every fishflow module
    they use (so editing a shared helper, e.g. the orientation bins, makes the tasks using it stale)."""
    h = hashlib.sha256()
    for mod in _fishflow_modules((spec.fn.__module__, *spec.stages)):
        h.update(mod.__name__.encode() + b"\0" + inspect.getsource(mod).encode())
    return h.hexdigest()[:16]
