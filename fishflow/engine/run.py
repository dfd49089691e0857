"""The engine: cache keys, staleness, and running a flow's tasks on dask over the store.

A task's cache key hashes canonical JSON of: the flow task id, the registered task, its code
fingerprint, the values of the parameters it declares (only those), the keys of its inputs, any input
file fingerprint, and the engine schema version. A task whose key is committed in the store is skipped.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import threading
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field

import dask
import numpy as np

from ..errors import FishflowError, ProblemList, io_cause, short
from .flow import Flow
from .params import Params, frame_fields, frame_problems, overlay
from .keys import changed_functions, code_fingerprint
from .registry import FUSIONS, TASKS, code_versions_of
from ..store import Committed, Store, cpu_seconds

__all__ = ["SCHEMA_VERSION", "Instance", "plan", "status", "execute", "Context"]

SCHEMA_VERSION = 1  # bump when the store layout or the engine's handling of outputs changes


def _canon(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


class ParamView:
    """The parameters a task declared, and only those: reading any other is a bug in the flow file."""

    def __init__(self, section_obj, allowed: set | None):
        object.__setattr__(self, "_obj", section_obj)
        object.__setattr__(self, "_allowed", allowed)

    def __getattr__(self, name):
        allowed = object.__getattribute__(self, "_allowed")
        obj = object.__getattribute__(self, "_obj")
        if allowed is not None and name not in allowed:
            raise FishflowError(f"task reads '{obj.section_name}.{name}' but the flow file does not "
                                f"declare it in the task's params")
        return getattr(obj, name)


@dataclass
class Instance:
    """A flow task bound to parameter values: its key and what the key is made of."""

    id: str
    run: str
    key: str
    material: dict
    inputs: dict  # input name -> (task id, key, output)
    params: dict  # section -> ParamView
    values: dict  # dotted name -> value (declared params)
    functions: dict = field(default_factory=dict)  # function -> code version: what "code" is the hash of

    @property
    def spec(self):
        return TASKS[self.run]


class _Sections(dict):
    def __missing__(self, sec):
        raise FishflowError(f"task reads params section '{sec}' but the flow file does not declare it")


def _declared(params: Params, names) -> tuple[dict, dict]:
    values, views = {}, _Sections()
    by_section: dict[str, set | None] = {}
    for name in names:
        sec, _, key = name.partition(".")
        if key:
            if by_section.get(sec, set()) is not None:
                by_section.setdefault(sec, set()).add(key)
        else:
            by_section[sec] = None
    for sec, keys in by_section.items():
        obj = params[sec]
        d = dataclasses.asdict(obj)
        for k in (d if keys is None else sorted(keys)):
            values[f"{sec}.{k}"] = d[k]
        views[sec] = ParamView(obj, keys)
    return values, views


def plan(flow: Flow, params: Params, targets=None) -> dict[str, Instance]:
    """Bind every task (up to ``targets``) to ``params`` and compute its cache key, in order."""
    for t in targets or ():
        if t not in flow.tasks:
            from ..errors import did_you_mean

            raise FishflowError(f"unknown task '{t}'{did_you_mean(t, flow.tasks)}")
    out: dict[str, Instance] = {}
    clip: dict[str, Params] = {}  # each task's clip: the params of the source it reads (its first input's)
    for tid in flow.order(targets):
        ft = flow.tasks[tid]
        spec = TASKS[ft.run]
        own = overlay(params, ft.with_, f"{flow.path}: task '{tid}': with") if ft.with_ else params
        values, views = _declared(own, ft.params)
        inputs = {}
        for name, ref in ft.inputs.items():
            for k, r in enumerate((ref,) if isinstance(ref, str) else ref):
                up, _, o = r.partition(".")
                o = o or flow.tasks[up].outputs[0]
                inputs[name if isinstance(ref, str) else f"{name}[{k}]"] = (up, out[up].key, o)
        first = ft.refs()[0][1].partition(".")[0] if ft.inputs else None
        clip[tid] = own if first is None else clip[first]
        functions = code_versions_of(spec)
        material = {
            "task": tid,
            "run": ft.run,
            "code": code_fingerprint(functions),
            "params": spec.key_params(values) if spec.key_params else values,
            "inputs": {n: f"{u}/{k}/{o}" for n, (u, k, o) in inputs.items()},
            "extra": spec.fingerprint(views) if spec.fingerprint else None,
            "schema": SCHEMA_VERSION,
        }
        key = hashlib.sha256(_canon(material).encode()).hexdigest()[:24]
        out[tid] = Instance(tid, ft.run, key, material, inputs, views, values, functions)
    for frame_params in {id(p): p for p in clip.values()}.values():
        check_frame(frame_params, {t: out[t] for t in out if clip[t] is frame_params})
    return out


def clip_frame(params: Params) -> tuple[int, int, str]:
    """Width and height (px) of the clip's frames, and what to call the frame in a message: the video's
    (``source.path``, probed), else the synthetic clip's."""
    path = params["source"].path
    if path:
        try:
            st = os.stat(path)
        except OSError:
            st = None
        return (*_video_size(path, st and (st.st_size, st.st_mtime_ns)), f"frame of {path}")
    syn = params["synthetic"]
    return syn.width, syn.height, "frame of the synthetic clip"


@functools.lru_cache(maxsize=8)
def _video_size(path, version):
    """A video's width and height (px), probed once per ``version`` of the file (its size and time) in
    this process: a sweep plans every point."""
    from ..io.video import probe

    info = probe(path)
    return info.width, info.height


def check_frame(params: Params, instances: dict[str, Instance]):
    """Refuse the regions and points (``params.frame_fields``) that the planned tasks read and that do
    not lie in the clip's frame, all in one :class:`ProblemList`, before anything runs. The frame is
    looked up only where such a parameter is set."""
    kinds = frame_fields()
    values = {k: v for inst in instances.values() for k, v in inst.values.items() if k in kinds and v is not None}
    if not values:
        return
    problems = frame_problems(values, *clip_frame(params))
    if problems:
        raise ProblemList("the parameters", problems)


def why_stale(store: Store, inst: Instance) -> str | None:
    """None if up to date, else the reason the task would run."""
    if store.committed(inst.id, inst.key):
        return None
    damage = store.damage(inst.id, inst.key)
    if damage:
        return f"its stored output is damaged ({damage}); a run sets it aside in quarantine/ and recomputes it"
    ref = store.read_ref(inst.id)
    if ref is None:
        return "never run" if not store.ref_damaged(inst.id) else "never run (its ref cannot be read)"
    if ref.get("key") == inst.key:  # committed once with these very inputs: the output went since
        return "output removed after it was committed (by gc, or by hand)"
    old = ref.get("material", {})
    reasons = []
    # the task's last commit against these parameters; the declared values as set (``values``, kept
    # beside the key's material) name what changed even where the key leaves a value out (a video's path)
    old_values, new_values = (ref["values"], inst.values) if "values" in ref else (old.get("params", {}),
                                                                                 inst.material["params"])
    new_values = json.loads(_canon(new_values))  # as the old ones came back from JSON (lists, not tuples)
    keyed = set(old.get("params", {})) | set(inst.material["params"])
    for k in sorted(keyed | set(old_values) | set(new_values)):
        a, b = old_values.get(k, "<unset>"), new_values.get(k, "<unset>")
        if a != b:
            # a value the key leaves out (a video's path, how frames are written) is named, and marked
            reasons.append(f"parameter {k} changed: {short(a, 300)} -> {short(b, 300)}"
                           f"{'' if k in keyed else ' (not part of the key)'}")
    for k in sorted(set(old.get("inputs", {})) | set(inst.material["inputs"])):
        if old.get("inputs", {}).get(k) != inst.material["inputs"].get(k):
            reasons.append(f"input {k} ({inst.material['inputs'].get(k, '?').split('/')[0]}) changed")
    if old.get("code") != inst.material["code"]:
        changed = changed_functions(ref.get("functions", {}), inst.functions) if "functions" in ref else []
        more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
        reasons.append(f"code changed: {', '.join(changed[:3])}{more}" if changed else "code changed")
    if old.get("extra") != inst.material["extra"]:
        reasons.append("input file changed")
    if old.get("schema") != inst.material["schema"]:
        reasons.append("engine schema changed")
    return "; ".join(reasons) or "output missing"


def status(store: Store, instances: dict[str, Instance]) -> list[tuple[str, str | None]]:
    return [(tid, why_stale(store, inst)) for tid, inst in instances.items()]


class Context:
    """What a task function sees: its params, its inputs, its staging output, and the dask runner."""

    def __init__(self, inst: Instance, store: Store, staging, runner, log):
        self.inst, self.store, self.out, self.runner, self._log = inst, store, staging, runner, log
        self.params = inst.params
        # Dask key suffix unique to this attempt: two runs of one task on a shared scheduler must not
        # be merged into one computation (the second one's chunk writes would never happen).
        self._tok = staging.token
        self.metrics: dict[str, float] = {}
        self.notes: list[str] = []
        self._n = 0

    @property
    def name(self):
        return self.inst.id

    def committed(self, name) -> Committed:
        up, key, _ = self.inst.inputs[name]
        c = self.store.committed(up, key)
        if c is None:  # it was there when the run was planned: removed since (gc, or by hand)
            raise FishflowError(f"input '{name}' of task '{self.name}' (the output of '{up}') is no longer in "
                                f"the store {self.store.url_root}; run again to recompute it")
        return c

    def input(self, name):
        """The input ``name`` loaded: a table dict, a read-only zarr array, bytes or JSON."""
        return self.committed(name).load(self.inst.inputs[name][2])

    def input_location(self, name) -> str:
        return self.committed(name).location(self.inst.inputs[name][2])

    def _many(self, name):
        k = 0
        while f"{name}[{k}]" in self.inst.inputs:
            k += 1
        return [f"{name}[{j}]" for j in range(k)] if k else [name]

    def inputs(self, name) -> list:
        """An input the flow may give as a list (``task(many=...)``), loaded: one object per element (one,
        for a single output)."""
        return [self.input(n) for n in self._many(name)]

    def input_locations(self, name) -> list[str]:
        return [self.input_location(n) for n in self._many(name)]

    def out_array(self, name):
        """An output already written in this task's staging folder, read back in full."""
        from ..store import open_array, read_symmetric

        arr = open_array(self.out.location(name), "r")
        return read_symmetric(arr) if self.out.kinds.get(name) == "symmetric" else np.asarray(arr[...])

    def delayed(self, fn, *args, part="", **kwargs):
        """``fn(*args)`` as a dask task whose key starts with this flow task's name."""
        self._n += 1
        label = f"{self.name}{'_' + part if part else ''}"
        return dask.delayed(fn, pure=False)(*args, dask_key_name=f"{label}-{self._n:05d}-{self._tok}",
                                            **kwargs)

    def share(self, obj, part="data"):
        """Put ``obj`` in the graph once, so many chunk tasks can use it without copies.

        On a distributed cluster it is sent to every worker first (``scatter(broadcast=True)``, for the
        small objects tasks share: a clip's description, a plate, per-frame columns). As one graph node,
        the scheduler sent all the tasks that depend on it to the worker holding it: a few such tasks
        (the one pass's two sample tasks) ran there one after the other while the other worker idled."""
        self._n += 1
        name = f"{self.name}_{part}-{self._n:05d}-{self._tok}"
        client = getattr(self.runner, "client", None)
        if client is not None:
            return client.scatter({name: obj}, broadcast=True, hash=False)[name]
        return dask.delayed(obj, name=name)

    def span(self, n, chunk, most=4):
        """Frames per task for a stage that walks chunks in order (decode, segment): up to ``most``
        chunks, so a task's fixed costs (an open and seek, ~12 ms for an AVI) and its read-ahead
        serve several chunks, while every worker still gets about 4 tasks."""
        return chunk * max(1, min(most, -(-n // (chunk * 4 * self.runner.parallelism))))

    def map_chunks(self, fn, n, chunk, *args, **kwargs):
        """Run ``fn(start, stop, *args)`` for every chunk of ``n`` frames, one dask task each."""
        tasks = [self.delayed(fn, s, min(n, s + chunk), *args, **kwargs) for s in range(0, n, chunk)]
        return self.compute(tasks)

    def compute(self, delayeds, progress=None):
        return self.runner.compute(delayeds, progress=progress)

    def metric(self, name, value):
        self.metrics[name] = float(value)

    def note(self, msg):
        self.notes.append(msg)
        self._log(f"  {self.name}: {msg}")


@dataclass
class Outcome:
    id: str
    key: str
    status: str  # ran | cached | skipped | failed
    seconds: float = 0.0
    reason: str | None = None
    metrics: dict = field(default_factory=dict)
    error: str | None = None
    started: float | None = None  # time.time() when the task began and when it was committed (ran only):
    finished: float | None = None  # with tasks run side by side, their seconds overlap
    cpu: float | None = None  # CPU seconds of this process and its children (cpu_seconds) while it ran


def run_instance(store: Store, inst: Instance, runner, log) -> Outcome:
    """Run ``inst`` unless its output is committed. An I/O failure (the store or a file went away), an
    input removed while the task ran, and a lost dask scheduler each become one clear error naming
    the task; what finished before it stays committed."""
    return _errors_named(f"task '{inst.id}'", store, runner, [inst], _run_instance, store, inst, runner, log)


def _errors_named(what, store, runner, insts, fn, *args):
    try:
        return fn(*args)
    except Exception as e:
        lost = runner.lost(e)
        if lost:
            raise FishflowError(f"the dask scheduler at {lost} went away during {what}; nothing of it was "
                                f"committed; the tasks committed before it are kept: run again to resume") from None
        if not isinstance(e, FishflowError):
            gone = _gone_inputs(store, insts)
            if gone:
                raise FishflowError(f"{what} failed: {gone}") from None
        cause = io_cause(e)
        if cause is None:
            raise
        raise FishflowError(f"{what} stopped on an I/O error ({format_exception(cause)}); store "
                            f"{store.url_root}: the tasks committed before it are kept; fix the cause and run "
                            f"again to resume") from e


def _gone_inputs(store: Store, insts) -> str | None:
    """The first input of ``insts`` (from outside them) whose committed output is no longer whole
    (removed, or damaged) since they were planned, said in a sentence; or None. Zarr reads a chunk
    file that is not there as its fill value, so an input removed while a task reads it may not fail
    the task at all: this is checked before every commit too."""
    own = {i.key for i in insts}
    for inst in insts:
        for name, (up, key, _) in inst.inputs.items():
            if key not in own and store.committed(up, key) is None:
                why = store.damage(up, key)
                return (f"its input '{name}' (the output of '{up}', {store.where(up, key)}) "
                        f"{'is damaged (' + why + ')' if why else 'was removed'} while the task ran; nothing "
                        f"of it was committed; run again to recompute it")
    return None


def _run_instance(store: Store, inst: Instance, runner, log) -> Outcome:
    reason = why_stale(store, inst)
    if reason is None:
        meta = store.committed(inst.id, inst.key).meta
        if store.read_ref(inst.id) is None and store.ref_damaged(inst.id):  # a torn ref, mended
            _write_ref(store, inst)
        return Outcome(inst.id, inst.key, "cached", 0.0, None, meta.get("metrics", {}))
    t0, started, c0 = time.perf_counter(), time.time(), cpu_seconds()
    staging = store.staging(inst.id, inst.key)
    ctx = Context(inst, store, staging, runner, log)
    try:
        inst.spec.fn(ctx)
        gone = _gone_inputs(store, [inst])
        if gone:
            raise FishflowError(f"task '{inst.id}' failed: {gone}")
        secs = time.perf_counter() - t0
        _commit(store, inst, staging, ctx, seconds=secs)
    except BaseException:
        _abort(staging)
        raise
    return Outcome(inst.id, inst.key, "ran", secs, reason, ctx.metrics, started=started, finished=time.time(),
                   cpu=cpu_seconds() - c0)


def to_run(store: Store, instances: dict[str, Instance], targets=None) -> set[str]:
    """Keys a run must compute: each target (a task id; None: every instance) whose output is not
    committed and, for each of those, the inputs whose outputs are not committed, and so on upstream.
    A missing output that only committed tasks read (a gc, or a hand, removed it) is not recomputed."""
    by_key = {i.key: i for i in instances.values()}
    stack = [i for tid, i in instances.items() if targets is None or tid in targets]
    need, seen = set(), set()
    while stack:
        inst = stack.pop()
        if inst.key in seen:
            continue
        seen.add(inst.key)
        if store.committed(inst.id, inst.key):
            continue
        need.add(inst.key)
        stack.extend(by_key[k] for (_, k, _) in inst.inputs.values())
    return need


def fusable(store: Store, head: Instance, instances, need=None):
    """The registered fusion (``registry.fusion``) and chain of instances that can run as one pass
    starting at ``head``, or None: every task of the chain must be computed by this run (not committed,
    in ``need``), each found once among ``instances`` (a sweep over a later task's parameters has several
    and runs them the usual way), each reading only outputs of the tasks before it in the chain, each
    input the output of its own name (``frames`` from ``frames``: the wiring the fusion was written for)."""
    for fu in FUSIONS:
        if fu.runs[0] != head.run:
            continue
        chain = [head]
        for run in fu.runs[1:]:
            keys = {i.key for i in chain}
            found = {i.key: i for i in instances if i.run == run and i.key not in keys and i.inputs
                     and all(k in keys and o == name for name, (_, k, o) in i.inputs.items())}
            if len(found) != 1:
                break
            chain.append(next(iter(found.values())))
        else:
            if all((need is None or i.key in need) and not store.committed(i.id, i.key) for i in chain):
                return fu, chain
    return None


def run_fused(store: Store, fu, chain: list[Instance], runner, log, on_commit=None) -> list[Outcome]:
    """Run ``chain`` (from :func:`fusable`) as one pass: each task gets its own context and staging; the
    tasks the fusion finishes are committed in chain order, each with its own key and metadata, as its
    own run would commit it. Returns their outcomes (the rest are left to run the usual way);
    ``on_commit(outcome)`` is called as each one commits, so a caller knows of it even if a later commit
    fails. The first task's seconds are the pass's; each later one's, its own commit's."""
    return _errors_named(f"task '{chain[0].id}' (one pass with {', '.join(i.id for i in chain[1:])})", store,
                         runner, chain, _run_fused, store, fu, chain, runner, log, on_commit)


def _run_fused(store, fu, chain, runner, log, on_commit):
    reasons = [why_stale(store, i) or "output missing" for i in chain]
    t0, started, c0 = time.perf_counter(), time.time(), cpu_seconds()
    stagings, outcomes = [], []
    try:
        for inst in chain:
            stagings.append(store.staging(inst.id, inst.key))
        ctxs = [Context(inst, store, st, runner, log) for inst, st in zip(chain, stagings)]
        finished = int(fu.fn(ctxs))
        names = ", ".join(i.id for i in chain[:finished])
        t_pass = time.perf_counter() - t0
        gone = _gone_inputs(store, chain)
        if gone:
            raise FishflowError(f"task '{chain[0].id}' (one pass) failed: {gone}")
        for inst, st, ctx, reason in list(zip(chain, stagings, ctxs, reasons))[:finished]:
            t1 = time.perf_counter()
            _commit(store, inst, st, ctx, seconds=time.perf_counter() - t0,
                    one_pass=[i.id for i in chain[:finished]], one_pass_seconds=t_pass)
            secs = time.perf_counter() - (t0 if not outcomes else t1)  # the pass is counted once, in the first
            c1 = cpu_seconds()
            outcomes.append(Outcome(inst.id, inst.key, "ran", secs, f"{reason}; one pass: {names}", ctx.metrics,
                                    started=started, finished=time.time(), cpu=c1 - c0))
            c0 = c1
            if on_commit is not None:
                on_commit(outcomes[-1])
    finally:
        for st in stagings[len(outcomes):]:  # what was not committed (all of it, after a failure)
            _abort(st)
    return outcomes


def _commit(store: Store, inst: Instance, staging, ctx: Context, **meta):
    """Commit ``inst``'s staged outputs with its metadata, then point its ref at them."""
    missing = [o for o in inst.spec.outputs if o not in staging.kinds]
    if missing:
        raise RuntimeError(f"task {inst.id} did not write outputs {missing}")
    staging.commit({"material": inst.material, "metrics": ctx.metrics, "notes": ctx.notes, **meta})
    _write_ref(store, inst)


def _write_ref(store: Store, inst: Instance):
    store.write_ref(inst.id, {"key": inst.key, "material": inst.material, "values": inst.values,
                              "functions": inst.functions})


def _abort(staging):
    try:
        staging.abort()
    except Exception as e:
        if io_cause(e) is None:
            raise
        # a store that failed fails the clean-up too; clean_staging removes the attempt later


def execute(store: Store, groups: list[dict[str, Instance]], runner, log=print, parallel=False, done=None,
            need=None, fuse=True):
    """Run every instance of every group (a group = one parameter point), each unique key once.

    Instances shared by several groups (same key) run once. With ``parallel`` (True, or how many at
    once), independent instances run at the same time (their dask work shares the cluster; True: as many
    as the cluster has threads, at least 2). Returns ``{key: Outcome}``; ``done``, if given,
    is filled as tasks finish, so a caller still knows what finished when a later task fails.
    ``need`` (keys, from ``to_run``; None: all): an instance outside it whose output is missing is
    ``skipped``, not run. ``fuse``: tasks that a registered fusion can run in one pass (``source``,
    ``background`` and ``segment`` decode, take the plate and segment each chunk of frames once) run so;
    False runs every task on its own.
    """
    unique: dict[str, Instance] = {}
    deps: dict[str, set] = {}
    points: dict[str, list[int]] = {}  # the parameter points (1-based) each key serves
    for n, g in enumerate(groups, start=1):
        for inst in g.values():
            unique.setdefault(inst.key, inst)
            deps.setdefault(inst.key, set()).update(k for (_, k, _) in inst.inputs.values())
            points.setdefault(inst.key, []).append(n)
    order = list(unique)
    done = {} if done is None else done
    lock = threading.Lock()

    def log_outcome(key, out):
        inst = unique[key]
        tail = f"  ({out.reason})" if out.reason else ""
        if len(groups) > 1:  # a sweep: which points this result serves
            pts = points[key]
            tail += "  [all points]" if len(pts) == len(groups) else \
                f"  [point{'s' if len(pts) > 1 else ''} {', '.join(map(str, pts))}]"
        cpu = f"  cpu {out.cpu:6.2f}s" if out.cpu is not None else ""
        log(f"{inst.id:<16} {out.status:<7} {out.seconds:7.2f}s{cpu}  {inst.key[:10]}{tail}")

    def one(key):
        """Run ``key``, with the tasks after it where a registered fusion runs them in one pass: their
        outcomes by key."""
        inst = unique[key]
        if need is not None and key not in need and not store.committed(inst.id, inst.key):
            outs = {key: Outcome(inst.id, key, "skipped", 0.0, "output missing, but no named task needs it")}
        else:
            outs = {}
            found = fusable(store, inst, [unique[k] for k in order if k not in done], need) if fuse else None
            if found is not None:
                committed = {}
                try:
                    run_fused(store, *found, runner, log, on_commit=lambda o: committed.__setitem__(o.key, o))
                except BaseException:  # what the pass committed before it failed is done, and said so
                    with lock:
                        done.update(committed)
                        for k, out in committed.items():
                            log_outcome(k, out)
                    raise
                outs = committed
            if key not in outs:  # no fusion, or it declined
                outs[key] = run_instance(store, inst, runner, log)
        with lock:
            for k, out in outs.items():
                log_outcome(k, out)
        return outs

    if not parallel:
        for key in order:
            if key not in done:
                done.update(one(key))
        return done
    pending = set(order)
    running = {}
    # as many tasks at once as the cluster has threads: each task's own dask work keeps them busy
    at_once = parallel if parallel is not True else max(2, runner.parallelism)
    with ThreadPoolExecutor(max_workers=at_once) as pool:
        while pending or running:
            with lock:
                pending -= set(done)
            for key in [k for k in order if k in pending and deps[k] <= set(done)]:
                pending.discard(key)
                running[pool.submit(one, key)] = key
            if not running:
                if pending:  # cannot happen: every input of a planned task is planned before it
                    raise RuntimeError(f"tasks whose inputs never run: {sorted(unique[k].id for k in pending)}")
                continue
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for f in finished:
                running.pop(f)
                done.update(f.result())
    return done


def format_exception(e: BaseException) -> str:
    """``Type: message`` on one line."""
    return " ".join("".join(traceback.format_exception_only(type(e), e)).split())
