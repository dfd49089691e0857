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

