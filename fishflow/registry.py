"""The registered tasks a flow file may name. Nothing else can be run from a flow file."""
from __future__ import annotations

import hashlib
import inspect
import sys
from dataclasses import dataclass, field
from types import ModuleType
from typing import Callable

__all__ = ["TaskSpec", "TASKS", "task", "code_fingerprint"]


@dataclass(frozen=True)
class TaskSpec:
    """A registered task: its function, named inputs and outputs, the params sections it may read.

    ``outputs`` maps each output name to its kind: ``array`` (zarr array), ``frames`` (zarr array chunked
    along t), ``table`` (dict of columns), ``png`` (image bytes), ``json``.
    ``stages`` are the pure modules it calls; their source is part of the code fingerprint.
    ``fingerprint`` optionally maps the task's params to extra key material (an input file's content).
    """

    name: str
    fn: Callable
    inputs: tuple
    outputs: dict
    sections: tuple
    stages: tuple = ()
    fingerprint: Callable | None = None
    doc: str = field(default="", compare=False)


TASKS: dict[str, TaskSpec] = {}


def task(name, *, inputs=(), outputs, sections=(), stages=(), fingerprint=None):
    """Register ``fn(ctx, **inputs)`` as the task ``name``."""

    def deco(fn):
        TASKS[name] = TaskSpec(name, fn, tuple(inputs), dict(outputs), tuple(sections), tuple(stages),
                               fingerprint, (fn.__doc__ or "").strip().split("\n")[0])
        return fn

    return deco


def _module_source(mod) -> bytes:
    if isinstance(mod, str):
        mod = sys.modules[mod]
    assert isinstance(mod, ModuleType)
    return inspect.getsource(mod).encode()


def code_fingerprint(spec: TaskSpec) -> str:
    """Hash of the task's module and the stage modules it declares."""
    h = hashlib.sha256()
    for mod in (spec.fn.__module__, *spec.stages):
        h.update(_module_source(mod))
    return h.hexdigest()[:16]
