"""The house: layers that import only downward."""
import subprocess
import sys

import pytest

from conftest import ROOT


def test_the_import_contracts_hold():
    pytest.importorskip("importlinter")
    lint = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
            "sys.exit(lint_imports_command())"]
    r = subprocess.run(lint, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout



def _sizes():
    """Every module of the package and every class in it, with its length in lines."""
    import ast

    for path in sorted((ROOT / "fishflow").rglob("*.py")):
        text = path.read_text()
        name = str(path.relative_to(ROOT))
        yield name, len(text.splitlines()), None
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef):
                yield name, node.end_lineno - node.lineno + 1, node.name


def test_no_module_over_600_lines_and_no_class_over_250():
    """A module is one job a reader can hold; past these sizes it is two (the rule the layout keeps)."""
    too_long = [f"{name}{':' + cls if cls else ''} ({n} lines)" for name, n, cls in _sizes()
                if n > (250 if cls else 600)]
    assert not too_long, "split by job: " + ", ".join(too_long)


def test_the_size_rule_sees_classes_and_modules():
    sizes = list(_sizes())
    assert any(cls == "HybridPlanner" and n > 100 for _, n, cls in sizes)
    assert any(name.endswith("engine/run.py") and cls is None and n > 100 for name, n, cls in sizes)
