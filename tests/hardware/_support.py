"""Shared helpers of the hardware tests: real pseudo-terminals and the ``magrs`` command."""

import contextlib
import os
import shutil
import subprocess
import sys
import time
import tty
from pathlib import Path


def open_pty():
    """A raw pseudo-terminal: (master fd, slave fd, slave path)."""
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def writer(fd):
    """A blocking ``write(bytes)`` into ``fd``."""

    def write(data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]

    return write


def magrs_cmd(*args):
    exe = shutil.which("magrs")
    return [exe, *args] if exe else [sys.executable, "-m", "magrs.cli", *args]


@contextlib.contextmanager
def emulator(*args):
    """``magrs emulate`` on a new pseudo-terminal; yields (process, port path)."""
    p = subprocess.Popen(magrs_cmd("emulate", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.startswith("PORT "), (line, p.stderr.read() if p.poll() is not None else "")
        yield p, line.split()[1]
    finally:
        if p.poll() is None:
            p.terminate()
        p.wait(timeout=10)
        p.stdout.close()
        p.stderr.close()


def wait_until_created(path: Path, timeout_s: float = 30.0) -> None:
    """Block until ``path`` exists (a ``magrs record`` creates its file once the port is open)."""
    t_end = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < t_end, f"{path} was not created within {timeout_s:g} s"
        time.sleep(0.02)
