"""Packet-to-pose latency of live tracking through a pseudo-terminal.

Runs ``magrs emulate`` (a separate process, like a real microcontroller) at
``--rate`` Hz on the paper's circle into a new pseudo-terminal, tracks it
in this process with :func:`magrs.hardware.live.track` (the pipeline: warm-started LM, first
frame cold) and prints the latency distribution, measured from the read that
completed each packet (its ``0x00`` delimiter) to the pose, and the frames lost.

    python benchmarks/serial_latency.py [--seconds 20] [--rate 200] [--protocol binary] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys

import numpy as np

import magrs
from magrs.hardware import latency_stats, track


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--protocol", choices=("binary", "text"), default="binary")
    ap.add_argument("--trajectory", default="circle")
    ap.add_argument("--json", help="also write the figures as JSON")
    args = ap.parse_args()

    n = round(args.seconds * args.rate)
    exe = shutil.which("magrs")
    cmd = [exe] if exe else [sys.executable, "-m", "magrs.cli"]
    cmd += ["emulate", "--rate", str(args.rate), "--frames", str(n + round(args.rate)), "--protocol", args.protocol]
    cmd += ["--trajectory", args.trajectory]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert emu.stdout is not None
        line = emu.stdout.readline()
        if not line.startswith("PORT "):
            print(f"emulator failed: {line}{emu.stderr.read() if emu.stderr else ''}", file=sys.stderr)
            return 1
        port = line.split()[1]
        res = track(port, magrs.Rig.default(), frames=n, protocol=args.protocol)
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    lat = latency_stats(res.latency_us)
    c = res.counters
    arrivals = res.frames / args.seconds
    print(f"magrs {magrs.__version__}, Python {platform.python_version()}, {platform.machine()}")
    print(f"{res.frames} frames at {args.rate:g} Hz ({args.protocol}, {args.trajectory}) over ~{args.seconds:g} s")
    print("packet-to-pose latency (us):")
    print(f"  mean {lat['mean']:8.1f}")
    print(f"  p50  {lat['p50']:8.1f}")
    print(f"  p99  {lat['p99']:8.1f}")
    print(f"  max  {lat['max']:8.1f}")
    print(f"  frames over 1 ms: {int(np.sum(res.latency_us > 1000))}")
    print(f"frames lost: {c.lost_frames} (gaps {c.sequence_gaps}, crc {c.crc_failures}, framing {c.framing_errors})")
    if args.json:
        fig = {
            "frames": res.frames,
            "rate_hz": args.rate,
            "protocol": args.protocol,
            "latency_us": lat,
            "over_1ms": int(np.sum(res.latency_us > 1000)),
            "lost_frames": c.lost_frames,
            "counters": c.as_dict(),
            "approx_rate_hz": arrivals,
        }
        with open(args.json, "w") as f:
            json.dump(fig, f, indent=2)
        print(f"wrote {args.json}")
    return 0 if c.lost_frames == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
