"""Benchmark script: the same figures as `magrs bench`, as a script.

python benchmarks/localize_speed.py --frames 5000 --scipy-frames 300 --json out.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from magrs.evaluate.bench import run

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--scipy-frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args()
    fig = run(n_frames=a.frames, scipy_frames=a.scipy_frames, seed=a.seed)
    if a.json:
        Path(a.json).write_text(json.dumps(fig, indent=2))
