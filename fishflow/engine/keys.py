"""Code versions of tasks, per function: what a task's cache key says about its code.

A task's code version is the hash of every fishflow function and class it calls, found from its own
function by resolving the names it uses (as Hamilton versions its nodes), each hashed from its syntax
tree with docstrings dropped and printed back without comments. So a comment or a docstring changes no
key, an edit to one stage re-runs only the tasks that reach that stage, and where an import sits (at the
top of a module or inside a function) makes no difference. Module-level constants a function reads (a
threshold, a table of names) are part of it by value.
"""
from __future__ import annotations

import ast
import builtins
import hashlib
import importlib
import inspect
import sys
import textwrap
from types import FunctionType, ModuleType

__all__ = ["code_versions", "code_fingerprint", "changed_functions"]

_ROOT = "fishflow"
_CONSTANTS = (int, float, complex, str, bytes, bool, type(None))


def _ours(obj) -> bool:
    name = obj.__name__ if isinstance(obj, ModuleType) else getattr(obj, "__module__", None)
    return isinstance(name, str) and (name == _ROOT or name.startswith(_ROOT + "."))


def _constant(value, depth=0):
    """``repr`` of a plain value (numbers, strings, numpy arrays, and tuples, lists, dicts, sets of them),
    else None."""
    if isinstance(value, _CONSTANTS):
        return repr(value)
    if type(value).__module__ == "numpy" and hasattr(value, "tobytes"):
        return f"{value.dtype}{getattr(value, 'shape', ())}:{hashlib.sha256(value.tobytes()).hexdigest()}"
    if depth > 4:
        return None
    if isinstance(value, (tuple, list, frozenset, set)):
        parts = [_constant(v, depth + 1) for v in value]
        return None if None in parts else f"{type(value).__name__}({sorted(parts) if isinstance(value, (set, frozenset)) else parts})"
    if isinstance(value, dict):
        parts = [(_constant(k, depth + 1), _constant(v, depth + 1)) for k, v in value.items()]
        return None if any(None in p for p in parts) else f"dict({parts})"
    return None


_DEFS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)


def _inner_bodies(node):
    """The statement lists right inside a statement: its body, else and finally, except and case bodies."""
    for field in ("body", "orelse", "finalbody"):
        yield getattr(node, field, ())
    for inner in (*getattr(node, "handlers", ()), *getattr(node, "cases", ())):
        yield inner.body


def _strip(stmts):
    """Drop docstrings, in place: the first string expression of every class and function body among
    ``stmts`` and nested in them. A definition is a statement, so only statement bodies are walked."""
    for node in stmts:
        for body in _inner_bodies(node):
            _strip(body)
        if isinstance(node, _DEFS):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return stmts


_MODULE_NODES: dict[str, tuple[ModuleType, dict]] = {}


def _module_nodes(module):
    """``{qualified name: syntax tree}`` of every function and class defined in ``module``, docstrings
    dropped; the module's source is parsed once per process (inspecting each function alone tokenizes
    its module again every time)."""
    hit = _MODULE_NODES.get(module.__name__)
    if hit is not None and hit[0] is module:
        return hit[1]
    nodes, dupes = {}, set()

    def index(body, prefix):
        for node in body:
            if isinstance(node, _DEFS):
                name = prefix + node.name
                if name in nodes:
                    dupes.add(name)
                nodes[name] = node
                index(node.body, name + ("." if isinstance(node, ast.ClassDef) else ".<locals>."))
            else:  # a definition under an if, a try, a with or a loop keeps the qualified name around it
                for inner in _inner_bodies(node):
                    index(inner, prefix)

    try:
        index(_strip(ast.parse(inspect.getsource(module)).body), "")
    except (OSError, TypeError, SyntaxError):
        pass
    for name in dupes:  # defined twice (under an if, say): which one runs is for inspect to say
        del nodes[name]
    _MODULE_NODES[module.__name__] = (module, nodes)
    return nodes


def _tree(obj):
    node = _module_nodes(sys.modules[obj.__module__]).get(obj.__qualname__)
    if node is not None:
        return ast.Module(body=[node], type_ignores=[])
    tree = ast.parse(textwrap.dedent(inspect.getsource(obj)))
    _strip(tree.body)
    return tree


def _references(tree):
    """Dotted names the code reads (``a``, ``a.b``, ``a.b.c``) and the modules it imports inside."""
    names, imports = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            chain, n = [], node
            while isinstance(n, ast.Attribute):
                chain.append(n.attr)
                n = n.value
            if isinstance(n, ast.Name):
                names.add(".".join([n.id, *reversed(chain)]))
        elif isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            imports.append(node)
    return names, imports


def _resolve(dotted, scope):
    """The object ``dotted`` names in ``scope`` (a module's globals), following attributes of modules and
    classes; None when it names nothing there (a local, an argument, a builtin)."""
    head, *rest = dotted.split(".")
    if head not in scope:
        return None
    obj = scope[head]
    for attr in rest:
        if not isinstance(obj, (ModuleType, type)) or not hasattr(obj, attr):
            break
        obj = getattr(obj, attr)
    return obj


def _imported(node, module):
    """Objects bound by an import statement found inside a function of ``module``."""
    out = []
    if isinstance(node, ast.Import):
        for a in node.names:
            if a.name.split(".")[0] == _ROOT:
                out.append(importlib.import_module(a.name))
        return out
    base = node.module or ""
    if node.level:
        package = module.__name__ if hasattr(module, "__path__") else module.__name__.rpartition(".")[0]
        for _ in range(node.level - 1):
            package = package.rpartition(".")[0]
        base = f"{package}.{base}" if base else package
    if base.split(".")[0] != _ROOT:
        return out
    mod = importlib.import_module(base)
    for a in node.names:
        obj = getattr(mod, a.name, None)
        out.append(obj if obj is not None else importlib.import_module(f"{base}.{a.name}"))
    return out


def _key(obj):
    return f"{obj.__module__}.{obj.__qualname__}"


_PARSED: dict[int, tuple] = {}


def _parsed(obj):
    """``(printed tree, names read, imports inside)`` of one function or class, or None when it has no
    source; parsed once per process, since every task reaches many of the same functions."""
    hit = _PARSED.get(id(obj))
    if hit is not None and hit[0] is obj:
        return hit[1]
    try:
        tree = _tree(obj)
    except (OSError, TypeError):  # no source (a builtin, a generated class): nothing of ours to hash
        return None
    one = (ast.unparse(tree).encode(), *_references(tree))
    _PARSED[id(obj)] = (obj, one)
    return one


def _version(obj):
    """``(hash, the fishflow functions and classes it reaches)`` of one function or class, or None when it
    has no source. The module-level values it reads are looked up at each call: they can be rebound."""
    parsed = _parsed(obj)
    if parsed is None:
        return None
    printed, names, imports = parsed
    module = sys.modules[obj.__module__]
    h, reached = hashlib.sha256(printed), []
    scope = dict(vars(module))
    for node in imports:
        for bound, alias in zip(_imported(node, module), node.names):
            scope[alias.asname or alias.name.split(".")[0]] = bound
    for dotted in sorted(names):
        target = _resolve(dotted, scope)
        if target is None or target is getattr(builtins, dotted, object()):
            continue
        if isinstance(target, (FunctionType, type)) and _ours(target):
            reached.append(target)
        elif isinstance(target, ModuleType):
            continue
        elif hasattr(target, "__wrapped__") and _ours(target.__wrapped__):
            reached.append(target.__wrapped__)
        else:
            value = _constant(target)
            if value is not None and dotted.split(".")[0] in vars(module):
                h.update(f"\0{dotted}={value}".encode())
    return h.hexdigest()[:16], reached


def code_versions(fn, *, skip=()) -> dict[str, str]:
    """``{qualified name: hash}`` of ``fn`` and every fishflow function and class it reaches.

    Parameters
    ----------
    fn : function
    skip : iterable of str
        Modules (and packages) whose functions are left out (the engine's own machinery, versioned by
        its schema).

    Returns
    -------
    dict
        One entry per function or class (its syntax tree without docstrings, printed back without
        comments, and the plain module-level values it reads).
    """
    skip = tuple(skip)
    versions, todo, seen = {}, [fn], set()
    while todo:
        obj = todo.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        module = sys.modules.get(obj.__module__)
        if module is None or any(obj.__module__ == s or obj.__module__.startswith(s + ".") for s in skip):
            continue
        one = _version(obj)
        if one is None:
            continue
        versions[_key(obj)], reached = one
        todo.extend(reached)
    return dict(sorted(versions.items()))


def code_fingerprint(versions) -> str:
    """One hash of a task's code versions (what its cache key holds)."""
    return hashlib.sha256(repr(sorted(versions.items())).encode()).hexdigest()[:16]


def changed_functions(old, new) -> list[str]:
    """Names of the functions whose version differs between two ``code_versions`` maps (added, removed or
    edited), sorted."""
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
