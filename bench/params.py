"""Time and memory of refusing a YAML alias bomb, against loading the project's own parameters.

Run: ``python bench/params.py``. The bomb is a params file of about 400 bytes: 10 levels of 9 aliases
under ``segment.threshold`` (9**10 values once expanded), given once as ``--params`` and once as one
``-S`` value. Each is read and validated as a command does (``fishflow.engine.params.load_params``), timed
in this process against ``load_params`` of ``params.yaml`` alone; the peak of Python's allocations
during each is shown too (tracemalloc).
"""
from __future__ import annotations

import tempfile
import time
import tracemalloc
from pathlib import Path

from fishflow.errors import FishflowError
from fishflow.engine.params import load_params, parse_override

ROOT = Path(__file__).resolve().parents[1]


def bomb_lines():
    names = "abcdefghij"
    lines = [f"    - &a [{','.join(['0'] * 9)}]"]
    return lines + [f"    - &{n} [{','.join(['*' + p] * 9)}]" for p, n in zip(names, names[1:])]


def timed(fn, repeat=5):
    """Best time of ``repeat`` calls (s) and the peak of Python allocations during one (MB)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return best, peak / 1e6


def refused(fn):
    def call():
        try:
            fn()
        except FishflowError:
            return
        raise AssertionError("the bomb was accepted")
    return call


def main():
    with tempfile.TemporaryDirectory() as tmp:
        bomb = Path(tmp) / "bomb.yaml"
        bomb.write_text("segment:\n  threshold:\n" + "\n".join(bomb_lines()) + "\n")
        value = "[" + ", ".join(line.strip()[2:] for line in bomb_lines()) + "]"
        params = ROOT / "params.yaml"
        base, base_mb = timed(lambda: load_params([params]))
        print(f"load_params(params.yaml)             {base * 1e3:8.2f} ms  peak {base_mb:6.2f} MB  (baseline)")
        for what, fn in ((f"--params bomb ({bomb.stat().st_size} bytes)",
                          refused(lambda: load_params([params, bomb]))),
                         ("-S segment.threshold=<bomb>", refused(lambda: load_params(
                             [params], [parse_override(f"segment.threshold={value}")])))):
            t, mb = timed(fn)
            print(f"{what:<36} {t * 1e3:8.2f} ms  peak {mb:6.2f} MB  ({t / base:.2f}x the baseline)")


if __name__ == "__main__":
    main()
