"""Bounded threads (issue 13): one shared Rust pool for the life of the process, whatever
``threads`` values were tried; a count beyond the cap refused with a MagrsError naming it."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

import magrs
from magrs import _core
from magrs._validate import MAX_THREADS

SCRIPT = textwrap.dedent(
    """
    import time
    import numpy as np
    import magrs

    def threads():
        with open("/proc/self/status") as f:
            return int(next(line for line in f if line.startswith("Threads:")).split()[1])

    rig = magrs.Rig.default()
    b = magrs.simulate(rig, np.tile([0.0, 0.0, 100.0, 0.0, 0.0, 1.0], (64, 1)))
    magrs.localize(b[:2], rig, threads=1)
    before = threads()
    refused = 0
    for k in range(1, 65):
        try:
            magrs.localize(b, rig, threads=k)
        except magrs.MagrsError:
            refused += 1
    for _ in range(100):  # the replaced pools' workers exit when their pool is dropped
        if threads() - before <= {cap}:
            break
        time.sleep(0.05)
    print(before, threads(), refused)
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_threads_1_to_64_leave_one_pool():
    p = subprocess.run(
        [sys.executable, "-c", SCRIPT.replace("{cap}", str(MAX_THREADS))], capture_output=True, text=True, check=True
    )
    before, after, refused = (int(v) for v in p.stdout.split())
    assert refused == max(0, 64 - MAX_THREADS)
    assert after - before <= MAX_THREADS, (before, after)  # one pool per size kept: sum(2..MAX) extra


def test_the_core_refuses_an_absurd_thread_count():
    rig = magrs.Rig.default()
    b = magrs.simulate(rig, np.tile([0.0, 0.0, 100.0, 0.0, 0.0, 1.0], (4, 1)))
    with pytest.raises(magrs.MagrsError, match="threads"):
        magrs.localize(b, rig, threads=10_000)
    with pytest.raises(magrs.MagrsError, match="threads: must be <="):
        _core.LookupTable(
            np.array([0.0, 1.0]),
            np.array([0.0, 1.0]),
            np.array([0.0, 1.0]),
            np.eye(3)[:1],
            np.zeros((8, 3)),
            np.zeros((8, 3)),
        ).apply(np.tile([0.5, 0.5, 0.5, 0.0, 0.0, 1.0], (4, 1)), iterations=1, threads=100_000)
