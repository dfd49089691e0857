import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
REAL_CLIP = SHARED / "data" / "idtracker_test_A.avi"


def fishflow(*args, store=None, check=None, timeout=600, env=None):
    """Run the fishflow CLI in a subprocess; returns CompletedProcess (text)."""
    cmd = [sys.executable, "-m", "fishflow", *args]
    if store is not None and args and args[0] in ("run", "status", "sweep", "export", "gc", "dag"):
        cmd += ["--store", str(store)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, **(env or {})})
    if check is not None:
        assert p.returncode == check, f"exit {p.returncode}\nSTDOUT:\n{p.stdout}\nSTDERR:\n{p.stderr}"
    return p


@pytest.fixture
def real_clip():
    if not REAL_CLIP.exists():
        pytest.skip(f"real clip {REAL_CLIP} not present")
    return REAL_CLIP
