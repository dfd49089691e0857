"""The source library on real footage: the paper's setting against the pooled library, with and without
rotation-invariant transitions.

Runs the flow up to ``plan`` on the shared eight-zebrafish clip (``flows/idtracker.params.yaml``) in three
settings and prints one markdown table (the one in docs/benchmarks.md):

- paper: one fish (``track.fish=longest``), no rotation (``loops.max_rotation_deg=0``);
- pooled: every fish (``track.fish=all``), no rotation;
- pooled + rotation: every fish, transitions may turn what follows (the default).

Each setting is planned twice: the scenario A-B-C and 50 random goals (``plan.random_goals=50``).

    python bench/library.py [--store DIR] [--clip PATH]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {"paper (one fish, no rotation)": ["track.fish=longest", "loops.max_rotation_deg=0"],
            "pooled": ["track.fish=all", "loops.max_rotation_deg=0"],
            "pooled + rotation": ["track.fish=all", "loops.max_rotation_deg=180"]}


def run(store, clip, overrides):
    cmd = [sys.executable, "-m", "fishflow", "run", "plan", "--params", str(ROOT / "flows/idtracker.params.yaml"),
           "--store", str(store), "-S", f"source.path={clip}"]
    for o in overrides:
        cmd += ["-S", o]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True)
    record = json.loads(sorted((Path(store) / "runs").glob("*.json"))[-1].read_text())
    return {t["id"]: t.get("metrics", {}) for t in record["tasks"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=None, help="store to run in (default: a temporary one)")
    ap.add_argument("--clip", default=str(ROOT.parent / "shared/data/idtracker_test_A.avi"))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        store = args.store or str(Path(tmp) / "store")
        print("| setting | library rows | transitions (loops) | frames in the strongly connected part | "
              "video share A-B-C | video share, 50 goals | KS speed | KS \\|turn\\| | goals reached |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, overrides in SETTINGS.items():
            abc = run(store, args.clip, overrides)
            many = run(store, args.clip, overrides + ["plan.random_goals=50"])
            lp, g, p = many["loops"], many["graph"], many["plan"]
            print(f"| {name} | {many['features']['n_rows']:.0f} | {lp['n_transitions']:.0f} ({lp['n_loops']:.0f}) | "
                  f"{g['video_nodes_kept']:.0f} | {abc['plan']['video_share']:.2f} | {p['video_share']:.2f} | "
                  f"{p['ks_speed']:.2f} | {p['ks_turn']:.2f} | {p['goals_reached'] * p['goals']:.0f}/{p['goals']:.0f} |",
                  flush=True)


if __name__ == "__main__":
    main()
