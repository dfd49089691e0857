"""Flow files: a declarative YAML DAG of registered tasks, validated at load into plain data."""
from __future__ import annotations

import dataclasses
import heapq
from dataclasses import dataclass
from pathlib import Path

from ..errors import FishflowError, ProblemList, did_you_mean
from .params import SECTIONS, read_text_bounded, read_yaml_text
from .registry import TASKS

__all__ = ["FlowTask", "Flow", "load_flow"]


@dataclass(frozen=True)
class FlowTask:
    id: str
    run: str
    inputs: dict  # input name -> "task_id.output", or a tuple of them (an input that takes many)
    params: tuple  # params sections (or section.key) it reads
    outputs: tuple
    with_: dict = dataclasses.field(default_factory=dict)  # "section.key" -> value, for this task only

    def refs(self):
        """``(input name, "task_id.output")`` for every reference, one per element of a list input."""
        return [(name, r) for name, ref in self.inputs.items() for r in ((ref,) if isinstance(ref, str) else ref)]

    def upstream(self) -> list[str]:
        return sorted({ref.partition(".")[0] for _, ref in self.refs()})


@dataclass(frozen=True)
class Flow:
    path: str
    tasks: dict  # id -> FlowTask, in file order

    def graph(self):
        """The flow as a networkx DiGraph (for ``fishflow dag`` and the report); imported only here, so
        commands that only run or inspect the flow do not load networkx (0.2 s of every command's start)."""
        import networkx as nx

        g = nx.DiGraph()
        for t in self.tasks.values():
            g.add_node(t.id)
            for up in t.upstream():
                g.add_edge(up, t.id)
        return g

    def _upstream(self) -> dict:
        """Each task's upstream tasks that the flow has (an unknown one is a validation problem)."""
        return {t.id: [u for u in t.upstream() if u in self.tasks] for t in self.tasks.values()}

    def order(self, targets=None) -> list[str]:
        """Task ids in a topological order, ties broken by file order; with ``targets``, only those and
        their ancestors. Raises ValueError on a cycle (:func:`load_flow` reports it first)."""
        up = self._upstream()
        keep = set(self.tasks)
        if targets:
            keep, todo = set(), list(targets)
            while todo:
                t = todo.pop()
                if t not in keep:
                    keep.add(t)
                    todo.extend(up.get(t, ()))
        index = {t: k for k, t in enumerate(self.tasks)}
        waiting = {t: len(up[t]) for t in self.tasks}
        down = {t: [] for t in self.tasks}
        for t, ups in up.items():
            for u in ups:
                down[u].append(t)
        ready = [(index[t], t) for t, k in waiting.items() if k == 0]
        heapq.heapify(ready)
        order = []
        while ready:
            _, t = heapq.heappop(ready)
            order.append(t)
            for d in down[t]:
                waiting[d] -= 1
                if waiting[d] == 0:
                    heapq.heappush(ready, (index[d], d))
        if len(order) != len(self.tasks):
            raise ValueError(f"the flow has a cycle: {' -> '.join(self.find_cycle())}")
        return [t for t in order if t in keep]

    def find_cycle(self) -> list[str] | None:
        """Task ids around one cycle, the first repeated at the end (``a -> b -> a``), or None."""
        up = self._upstream()
        state, path = {}, []  # state: 1 on the current path, 2 done

        def visit(t):
            state[t] = 1
            path.append(t)
            for u in up[t]:
                if state.get(u) == 1:
                    return path[path.index(u):] + [u]
                if u not in state:
                    found = visit(u)
                    if found:
                        return found
            state[t] = 2
            path.pop()
            return None

        for t in self.tasks:
            if t not in state:
                found = visit(t)
                if found:
                    return found[::-1]  # walked upstream: read it downstream
        return None

    def find_output(self, name: str) -> tuple[str, str]:
        """Resolve ``task``, ``task.output`` or a unique output name to ``(task_id, output)``."""
        tid, _, out = name.partition(".")
        if tid in self.tasks:
            t = self.tasks[tid]
            out = out or t.outputs[0]
            if out not in t.outputs:
                raise FishflowError(f"task '{tid}' has no output '{out}'{did_you_mean(out, t.outputs)}")
            return tid, out
        owners = [(t.id, name) for t in self.tasks.values() if name in t.outputs]
        if len(owners) == 1:
            return owners[0]
        outputs = {o for t in self.tasks.values() for o in t.outputs}
        everything = [*self.tasks, *outputs, *(f"{t.id}.{o}" for t in self.tasks.values() for o in t.outputs)]
        if owners:
            raise FishflowError(f"'{name}' is an output of several tasks: "
                                + ", ".join(f"{a}.{b}" for a, b in owners))
        raise FishflowError(f"no task or output named '{name}'{did_you_mean(name, everything)}")


def load_flow(path) -> Flow:
    """Read and validate a flow file; every problem is collected and reported together."""
    path = Path(path)
    data = read_yaml_text(read_text_bounded(path, "flow file"), f"flow file {path}")
    where = str(path)
    if not isinstance(data, dict) or not isinstance(data.get("tasks"), list):
        raise FishflowError(f"{where}: expected a mapping with a 'tasks' list")
    if not data["tasks"]:
        raise FishflowError(f"{where}: the 'tasks' list is empty: list at least one task")
    problems: list[str] = []
    tasks: dict[str, FlowTask] = {}
    for i, raw in enumerate(data["tasks"]):
        if not isinstance(raw, dict) or "id" not in raw:
            problems.append(f"tasks[{i}] needs an 'id'")
            continue
        tid = str(raw["id"])
        run = str(raw.get("run", tid))
        fields = ["id", "run", "inputs", "params", "outputs", "with"]
        for k in sorted(set(raw) - set(fields)):
            problems.append(f"task '{tid}': unknown field '{k}'{did_you_mean(k, fields)}")
        if tid in tasks:
            problems.append(f"task id '{tid}' is used twice")
        if not tid.isidentifier():
            problems.append(f"task id '{tid}' must be a name of letters, digits and '_'")
        spec = TASKS.get(run)
        if spec is None:
            problems.append(f"task '{tid}': unknown task '{run}'{did_you_mean(run, TASKS)}")
        inputs = raw.get("inputs") or {}
        if not isinstance(inputs, dict):
            problems.append(f"task '{tid}': inputs must map input names to 'task.output'")
            inputs = {}
        params = raw.get("params") or ()
        params = (params,) if isinstance(params, str) else params
        if not isinstance(params, (list, tuple)) or not all(isinstance(p, str) for p in params):
            problems.append(f"task '{tid}': params must be a list of section or section.key names")
            params = ()
        params = tuple(params)
        with_ = _with(raw.get("with"), tid, params, path, problems)
        for name, ref in list(inputs.items()):
            if isinstance(ref, list) and spec is not None and name not in spec.many:
                problems.append(f"task '{tid}': input '{name}' takes one 'task.output', not a list"
                                + (f" (task '{run}' takes lists for {', '.join(spec.many)})" if spec.many else ""))
            if isinstance(ref, list):
                if not ref:
                    problems.append(f"task '{tid}': input '{name}' is an empty list: name at least one 'task.output'")
                inputs[name] = tuple(str(r) for r in ref)
            else:
                inputs[name] = str(ref)
        outputs = tuple(raw.get("outputs") or (spec.outputs if spec else ()))
        if spec is not None:
            for name in spec.inputs:
                if name not in inputs:
                    problems.append(f"task '{tid}': missing input '{name}' (task '{run}' needs "
                                    f"{', '.join(spec.inputs)})")
            for name in inputs:
                if name not in spec.inputs:
                    problems.append(f"task '{tid}': unknown input '{name}'{did_you_mean(name, spec.inputs)}")
            for o in outputs:
                if o not in spec.outputs:
                    problems.append(f"task '{tid}': unknown output '{o}'{did_you_mean(o, spec.outputs)}")
            for p in params:
                sec, _, key = p.partition(".")
                if sec not in SECTIONS:
                    problems.append(f"task '{tid}': unknown params section '{p}'{did_you_mean(sec, SECTIONS)}")
                elif key and key not in {f.name for f in dataclasses.fields(SECTIONS[sec])}:
                    names = [f"{sec}.{f.name}" for f in dataclasses.fields(SECTIONS[sec])]
                    problems.append(f"task '{tid}': unknown parameter '{p}'{did_you_mean(p, names)}")
                elif sec not in spec.sections:
                    problems.append(f"task '{tid}': task '{run}' does not read params '{p}' (it reads "
                                    f"{', '.join(spec.sections) or 'none'})")
            declared = {p.partition(".")[0] for p in params}
            typo = any(sec not in SECTIONS for sec in declared)  # reported above, with its did-you-mean
            for sec in spec.sections:
                if sec not in declared and not typo:
                    problems.append(f"task '{tid}': task '{run}' reads params section '{sec}', which its params "
                                    f"do not list: add '{sec}' (or the '{sec}.<key>' names it uses)")
        tasks[tid] = FlowTask(tid, run, {str(k): v for k, v in inputs.items()}, params, outputs, with_)
    for t in tasks.values():
        for name, ref in t.refs():
            up, dot, out = ref.partition(".")
            if up not in tasks:
                problems.append(f"task '{t.id}': input '{name}' names unknown task '{up}'"
                                f"{did_you_mean(up, tasks)}")
            elif dot and out not in tasks[up].outputs:
                problems.append(f"task '{t.id}': input '{name}' names unknown output '{ref}'"
                                f"{did_you_mean(out, tasks[up].outputs)}")
    flow = Flow(where, tasks)
    cycle = flow.find_cycle()
    if cycle:
        problems.append("cycle: " + " -> ".join(cycle))
    if problems:
        raise ProblemList(where, problems)
    return flow


def _with(raw, tid, params, path, problems) -> dict:
    """A task's ``with``: parameter values for this task only (``section.key: value``), each one it declares
    in its params (their values are checked when the flow is planned). A relative path is relative to the
    flow file."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        problems.append(f"task '{tid}': with must map 'section.key' names to values")
        return {}
    out = {}
    for key, value in raw.items():
        key = str(key)
        sec, _, name = key.partition(".")
        fields = {f.name: f for f in dataclasses.fields(SECTIONS[sec])} if sec in SECTIONS else {}
        if name not in fields:
            names = [f"{s}.{f.name}" for s, c in SECTIONS.items() for f in dataclasses.fields(c)]
            problems.append(f"task '{tid}': with: unknown parameter '{key}'{did_you_mean(key, names)}")
            continue
        if sec not in params and key not in params:
            problems.append(f"task '{tid}': with: '{key}' is not among the params the task declares")
            continue
        if fields[name].metadata.get("path") and isinstance(value, str) and value and \
                not Path(value).is_absolute() and "://" not in value:
            value = str(Path(path).resolve().parent / value)
        out[key] = value
    return out
