"""Benchmark script: the fuzz suite of tests/test_fuzz.py at a long budget (issue 13).

python benchmarks/fuzz.py [--examples 2000] [--json out.json] [-k EXPR]

Runs every property of tests/test_fuzz.py with ``--examples`` generated inputs
each (malformed recordings, also through ``magrs rig --from``, poses files,
model.json, rig TOML, lookup tables (.npz), PIRNet checkpoints (.pt), serial
byte streams, and the exact round trips; ``-k`` selects properties as pytest's
``-k`` does, e.g. ``-k "lookup or checkpoint"``) and
prints how many inputs of each file type were tried; the exit status is
pytest's (0: no input gave anything but a MagrsError or a valid result).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=2000, help="generated inputs per property")
    ap.add_argument("--json", help="also write the counts here")
    ap.add_argument("-k", dest="select", help="only the properties matching this pytest -k expression")
    args = ap.parse_args()
    os.environ["MAGRS_FUZZ_EXAMPLES"] = str(args.examples)
    sys.path.insert(0, str(ROOT / "tests"))
    import pytest

    t0 = time.perf_counter()
    select = ["-k", args.select] if args.select else []
    flags = ["-q", "-p", "no:warnings", "-p", "no:cacheprovider", *select]
    rc = pytest.main([str(ROOT / "tests" / "test_fuzz.py"), *flags])
    import test_fuzz

    out = {"examples_per_property": args.examples, "inputs_tried": test_fuzz.COUNTS, "pytest_exit": int(rc),
           "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return int(rc)


if __name__ == "__main__":
    sys.exit(main())
