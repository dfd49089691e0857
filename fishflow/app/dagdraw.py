"""The task graph drawn by Graphviz's ``dot`` (Debian's ``graphviz`` package): a layered layout whose edges
are routed around the boxes, so no edge runs through a task's label.

``dot`` is a program, not a Python package: where it is missing, :func:`draw` returns False and the caller
draws its own, simpler picture.
"""
from __future__ import annotations

import html
import shutil
import subprocess
from pathlib import Path

import networkx as nx

__all__ = ["dot_program", "dot_source", "draw", "plain_layout"]


def dot_program() -> str | None:
    """The path of Graphviz's ``dot``, or None when it is not installed."""
    return shutil.which("dot")


def _q(text: str) -> str:
    return '"' + str(text).replace("\\", "\\\\").replace('"', '\\"') + '"'


def dot_source(g: nx.DiGraph, labels: dict, fills: dict, dashed=(), legend=()) -> str:
    """The DOT text of ``g``: one rounded box per node with its ``labels`` (lines joined by newlines) and
    ``fills`` colour, ``dashed`` nodes outlined in grey dashes, and a row of coloured ``legend`` entries
    ``(name, colour)`` under the graph."""
    lines = ["digraph fishflow {",
             '  graph [rankdir=TB, nodesep=0.3, ranksep=0.45, fontname="DejaVu Sans", fontsize=11, labelloc=b];',
             '  node [shape=box, style="rounded,filled", fontname="DejaVu Sans", fontsize=11, margin="0.12,0.05"];',
             '  edge [color="#555555", arrowsize=0.7];']
    for n in g:
        style = ', style="rounded,filled,dashed", color="#aaaaaa"' if n in dashed else ""
        label = "\\n".join(_q(line)[1:-1] for line in str(labels.get(n, n)).split("\n"))
        lines.append(f"  {_q(n)} [label=\"{label}\", fillcolor=\"{fills.get(n, '#ffffff')}\"{style}];")
    for u, v in g.edges:
        lines.append(f"  {_q(u)} -> {_q(v)};")
    if legend:
        cells = "".join(f'<td bgcolor="{c}" border="1">&nbsp;{html.escape(name)}&nbsp;</td>' for name, c in legend)
        lines.append(f'  label=<<table border="0" cellspacing="6"><tr>{cells}</tr></table>>;')
    lines.append("}")
    return "\n".join(lines) + "\n"


def draw(source: str, path, fmt: str | None = None, dot: str | None = None) -> bool:
    """Lay out and write the DOT ``source`` to ``path`` (format from its suffix: svg, png or pdf) with
    ``dot`` (default: the one on PATH). Returns False, writing nothing, when there is no ``dot``."""
    dot = dot or dot_program()
    if dot is None:
        return False
    path = Path(path)
    fmt = fmt or path.suffix.lower().lstrip(".")
    extra = ["-Gdpi=110"] if fmt == "png" else []
    picture = subprocess.run([dot, f"-T{fmt}", *extra], input=source.encode(), capture_output=True, check=True,
                             timeout=60).stdout
    path.write_bytes(picture)
    return True


def plain_layout(source: str, dot: str | None = None) -> tuple[dict, list]:
    """``dot``'s layout of ``source`` (``-Tplain``): node boxes ``{name: (x, y, width, height)}`` (centre
    and size, inches) and edges ``[(tail, head, [(x, y), ...] B-spline control points)]``."""
    text = subprocess.run([dot or dot_program(), "-Tplain"], input=source.encode(), capture_output=True,
                          check=True, timeout=60).stdout.decode()
    nodes, edges = {}, []
    for line in text.splitlines():
        f = _split(line)
        if f and f[0] == "node":
            nodes[f[1]] = tuple(map(float, f[2:6]))
        elif f and f[0] == "edge":
            n = int(f[3])
            pts = [(float(f[4 + 2 * i]), float(f[5 + 2 * i])) for i in range(n)]
            edges.append((f[1], f[2], pts))
    return nodes, edges


def _split(line: str) -> list[str]:
    """Fields of a ``-Tplain`` line: words, or double-quoted strings with backslash escapes."""
    out, i = [], 0
    while i < len(line):
        if line[i] == " ":
            i += 1
        elif line[i] == '"':
            j, word = i + 1, []
            while j < len(line) and line[j] != '"':
                if line[j] == "\\" and j + 1 < len(line):
                    j += 1
                word.append(line[j])
                j += 1
            out.append("".join(word))
            i = j + 1
        else:
            j = line.find(" ", i)
            j = len(line) if j < 0 else j
            out.append(line[i:j])
            i = j
    return out
