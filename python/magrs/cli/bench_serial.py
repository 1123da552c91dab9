"""The serial packet-to-pose row of ``magrs bench --serial SECONDS``: ``magrs emulate``
(a separate process, like a microcontroller) into a pseudo-terminal, tracked in this
process by :func:`magrs.hardware.track` (the live Tracker.step path)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from typing import Callable

import numpy as np

from ..errors import MagrsError
from ..hardware import latency_stats, track
from ..rig import Rig


def serial_latency(
    seconds: float, rate_hz: float = 200.0, protocol: str = "binary", busy_poll: bool = False
) -> dict[str, float]:
    """Packet-to-pose latency statistics (us: ``mean``, ``p50``, ``p99``, ``max``), ``lost``
    frames and ``cpu`` (this process's CPU time over the wall time while tracking, % of one
    core) of ``seconds`` of emulated frames at ``rate_hz`` through a pseudo-terminal
    (``busy_poll``: how the reader waits for bytes, :class:`magrs.hardware.SerialReader`)."""
    n = max(1, round(seconds * rate_hz))
    exe = shutil.which("magrs")
    cmd = [exe] if exe else [sys.executable, "-m", "magrs.cli"]
    cmd += ["emulate", "--rate", str(rate_hz), "--frames", str(n + round(rate_hz)), "--protocol", protocol]
    emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert emu.stdout is not None
        line = emu.stdout.readline()
        if not line.startswith("PORT "):
            raise MagrsError(f"--serial: the emulator did not start ({line.strip() or 'no output'})")
        wall, cpu = time.perf_counter(), time.process_time()
        res = track(line.split()[1], Rig.default(), frames=n, protocol=protocol, busy_poll=busy_poll)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    stats = {k: float(v) for k, v in latency_stats(res.latency_us).items()}
    stats["lost"] = float(res.counters.lost_frames)
    stats["over_1ms"] = float(np.sum(np.asarray(res.latency_us) > 1000))
    stats["cpu"] = 100.0 * cpu / max(wall, 1e-9)
    return stats


def serial_row(seconds: float) -> Callable[[], dict[str, float]]:
    """The ``serial=`` callable of :func:`magrs.evaluate.bench.run`: the default reader, then
    the busy-polling one (``busy_``-prefixed figures)."""

    def both() -> dict[str, float]:
        stats = serial_latency(seconds)
        stats.update({f"busy_{k}": v for k, v in serial_latency(seconds, busy_poll=True).items()})
        return stats

    return both
