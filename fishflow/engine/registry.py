"""The registered tasks a flow file may name. Nothing else can be run from a flow file."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

__all__ = ["TaskSpec", "TASKS", "task", "Fusion", "FUSIONS", "fusion", "code_versions_of"]


@dataclass(frozen=True)
class TaskSpec:
    """A registered task: its function, named inputs and outputs, the params sections it may read.

    ``outputs`` maps each output name to its kind: ``array`` (zarr array), ``frames`` (zarr array chunked
    along t), ``symmetric`` (a square zarr array stored as its chunks above the diagonal and the lower
    triangle of each diagonal chunk, loaded whole by ``store.read_symmetric``), ``table`` (dict of
    columns), ``png`` (image bytes), ``json``.
    ``fingerprint`` optionally maps the task's params to extra key material (an input file's content).
    ``key_params`` optionally drops declared params that cannot affect this run's outputs (given all
    declared values, returns the ones to key on), so changing them leaves the task cached.
    """

    name: str
    fn: Callable
    inputs: tuple
    outputs: dict
    sections: tuple
    fingerprint: Callable | None = None
    doc: str = field(default="", compare=False)
    key_params: Callable | None = None
    many: tuple = ()  # inputs a flow may give as a list of outputs (``Context.inputs``)


TASKS: dict[str, TaskSpec] = {}


def task(name, *, inputs=(), outputs, sections=(), fingerprint=None, key_params=None, many=()):
    """Register ``fn(ctx, **inputs)`` as the task ``name``; the inputs named in ``many`` may each be a list
    of outputs in a flow (one per source of a fan-in)."""

    def deco(fn):
        TASKS[name] = TaskSpec(name, fn, tuple(inputs), dict(outputs), tuple(sections), fingerprint,
                               (fn.__doc__ or "").strip().split("\n")[0], key_params, tuple(many))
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


# The engine's own machinery is versioned by SCHEMA_VERSION, not by its source.
ENGINE_MODULES = ("fishflow.engine", "fishflow.store", "fishflow.errors", "fishflow.app", "fishflow.runtime.cluster")


_VERSIONS: dict = {}


def code_versions_of(spec: TaskSpec) -> dict:
    """``{function: hash}`` of the task's function and every fishflow function and class it reaches
    (:func:`fishflow.engine.keys.code_versions`): what its cache key holds of its code. Computed once per
    process (the code does not change under a running process)."""
    from .keys import code_versions

    if spec.name not in _VERSIONS:
        versions = code_versions(spec.fn, skip=ENGINE_MODULES)
        for fu in FUSIONS:  # a one-pass way to compute this task writes its outputs too
            if spec.name in fu.runs:
                versions.update(code_versions(fu.fn, skip=ENGINE_MODULES))
        _VERSIONS[spec.name] = versions
    return dict(_VERSIONS[spec.name])
