"""One BLAS thread while the diagnosis solves its normal equations.

The selection forms ``JᵀJ`` of tall, narrow Jacobians (10⁵ residual rows,
tens of columns) many times. OpenBLAS splits each product over every core
and its threads wait for one another; on a busy machine (more runnable
threads than cores) one such product of a 75,000 x 75 Jacobian took 1.75 s
with 2 threads against 0.05 s with one (measured on the 2-core development
machine at load 7). The Rust core keeps its own thread pool for the model
evaluations, so the diagnosis asks OpenBLAS for one thread and gives the
previous count back afterwards. Where no OpenBLAS is found (another BLAS,
another platform) nothing changes.
"""

from __future__ import annotations

import ctypes
import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

#: (setter, getter) symbol names of the OpenBLAS builds numpy and scipy ship.
_SYMBOLS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


def _openblas_controls() -> list[tuple[Any, Any]]:
    """(setter, getter) of every OpenBLAS loaded in this process (Linux: from /proc/self/maps)."""
    try:
        with open("/proc/self/maps") as f:
            maps = f.read()
    except OSError:
        return []
    out = []
    for path in sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", maps))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                out.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return out


def blas_threads() -> list[int]:
    """The thread count of every OpenBLAS loaded (empty: none found)."""
    return [int(get()) for _, get in _openblas_controls()]


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the body with one OpenBLAS thread; the previous counts are restored after."""
    controls = _openblas_controls()
    before = [int(get()) for _, get in controls]
    for set_, _ in controls:
        set_(1)
    try:
        yield
    finally:
        for (set_, _), n in zip(controls, before):
            set_(max(n, 1))
