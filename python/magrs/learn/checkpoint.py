"""Strict reads of PIRNet checkpoints (``.pt``, issue 13).

A checkpoint is opened with ``torch.load(weights_only=True)`` only: tensors and
plain data, never arbitrary pickled objects. Whatever is wrong with the file
(missing, truncated, corrupt, objects that are not weights) becomes one
:class:`~magrs.errors.FormatError` line naming the file and the item; torch's
own advice to retry with ``weights_only=False`` (unsafe for a file one did not
write) is never passed on.

:class:`CheckpointItems` reads the items of the loaded dict with their types,
shapes and ranges checked (:func:`magrs.learn.pirnet.load_pirnet` uses it).
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import zipfile
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from ..errors import FormatError

CONFIG_LIMITS = {
    "rows": (0, 1024),
    "cols": (0, 1024),
    "features": (1, 4096),
    "blocks": (0, 64),
    "hidden": (1, 4096),
    "fourier": (0, 64),
    "kernels": (1, 256),
}
"""Integer ranges of the architecture keys (a checkpoint cannot make magrs build a huge network)."""


def _one_line(e: BaseException) -> str:
    """``type: first line`` of an exception, without any retry-unsafely advice."""
    text = str(e).strip()
    if isinstance(e, pickle.UnpicklingError) or "weights_only" in text or "Weights only" in text:
        return "it holds objects other than tensors and plain data, which magrs never unpickles"
    return f"truncated or corrupt: {_one_line_raw(e)}"


def one_line(text: str, limit: int = 400) -> str:
    """``text`` on one line (whitespace runs collapsed: a value's repr may span lines), at most ``limit`` characters."""
    flat = " ".join(text.split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def _one_line_raw(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {(lines[0] if lines else '')[:200]}"


def read_checkpoint(path: Union[str, Path], torch: Any) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU (``torch``: the module), or a
    one-line :class:`FormatError`."""
    p = Path(path)
    if not p.exists():
        raise FormatError(f"{path}: no such PIRNet model file")
    if p.is_dir():
        raise FormatError(f"{path}: a folder, not a PIRNet model file")
    _check_members(p)
    try:
        return torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for a bad file
        raise FormatError(f"{path}: not a readable PIRNet model ({_one_line(e)})") from None


def _check_members(path: Path) -> None:
    """The CRC-32 of every member of a torch zip checkpoint (torch does not check them,
    so flipped bytes in the weights would load silently); members stored without a CRC pass."""
    try:
        if not zipfile.is_zipfile(path):
            return  # a legacy or foreign file: torch.load judges it
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                if info.CRC != 0 or info.file_size == 0:
                    with z.open(info) as f:
                        while f.read(1 << 20):
                            pass
    except Exception as e:  # BadZipFile (CRC, truncation), zlib, OSError
        raise FormatError(f"{path}: not a readable PIRNet model (truncated or corrupt: {_one_line_raw(e)})") from None


class CheckpointItems:
    """Typed, checked reads of the items of a loaded checkpoint dict.

    Parameters
    ----------
    doc : Any
        What :func:`read_checkpoint` returned.
    path : str or Path
        The file (named in every error).
    torch : module
        torch (imported by the caller: this module never imports the PIRNet code).
    """

    def __init__(self, doc: Any, path: Union[str, Path], torch: Any) -> None:
        self.torch = torch
        if not isinstance(doc, dict):
            raise FormatError(f"{path}: not a magrs PIRNet model (a {type(doc).__name__}, not a dict)")
        self.doc, self.path = doc, path

    def fail(self, name: str, why: str) -> FormatError:
        """The error for item ``name`` (one line)."""
        return FormatError(one_line(f"{self.path}: PIRNet model item {name}: {why}"))

    def get(self, name: str, default: Any = None) -> Any:
        """The raw item (``default`` when absent)."""
        return self.doc.get(name, default)

    def require(self, name: str) -> Any:
        """The raw item; a :class:`FormatError` when absent."""
        if name not in self.doc:
            raise FormatError(f"{self.path}: PIRNet model lacks {name}")
        return self.doc[name]

    def table(self, name: str) -> dict[str, Any]:
        """A required dict item with string keys."""
        v = self.require(name)
        if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
            raise self.fail(name, f"expected a table, got {type(v).__name__}")
        return v

    def dataclass_of(self, name: str, cls: Any, check: Any) -> Any:
        """``cls(**table)``: unknown keys refused, each value checked by ``check(key, value)``."""
        d = self.table(name)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise self.fail(name, f"unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
        return cls(**{k: check(f"{name}.{k}", v) for k, v in d.items()})

    def number(self, name: str, v: Any, *, positive: bool = False) -> float:
        """A finite real number (``> 0`` when ``positive``)."""
        try:
            ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
        except OverflowError:  # an int beyond float
            ok = False
        if not ok:
            raise self.fail(name, f"must be a finite number, got {v!r}"[:200])
        if positive and not v > 0:
            raise self.fail(name, f"must be > 0, got {v!r}")
        return float(v)

    def vector(self, name: str, v: Any, n: int, *, positive: bool = False) -> tuple[float, ...]:
        """``n`` finite numbers (a list or tuple)."""
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.fail(name, f"expected {n} numbers, got {v!r}"[:200])
        return tuple(self.number(name, x, positive=positive) for x in v)

    def integer(self, name: str, v: Any, lo: int, hi: int) -> int:
        """An integer in ``[lo, hi]``."""
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.fail(name, f"must be an integer in [{lo}, {hi}], got {v!r}"[:200])
        return v

    def array(self, name: str, v: Any, shape: tuple[int, ...]) -> Optional[np.ndarray]:
        """None, or a finite float64 array of ``shape``."""
        if v is None:
            return None
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise self.fail(name, f"not an array of numbers ({e})") from None
        if a.shape != shape or not np.isfinite(a).all():
            raise self.fail(name, f"expected finite numbers of shape {shape}, got shape {a.shape}")
        return a

    def weights(self, name: str = "state_dict") -> dict[str, Any]:
        """The network weights: a dict of finite floating-point tensors."""
        torch = self.torch
        d = self.table(name)
        for k, t in d.items():
            if not isinstance(t, torch.Tensor):
                raise self.fail(f"{name}[{k!r}]", f"expected a tensor, got {type(t).__name__}")
            if not (t.is_floating_point() or t.dtype in (torch.int64, torch.int32)):
                raise self.fail(f"{name}[{k!r}]", f"unexpected dtype {t.dtype}")
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise self.fail(f"{name}[{k!r}]", "holds NaN or infinite weights")
        return d


def state_dict_error(e: BaseException) -> str:
    """torch's multi-line ``load_state_dict`` error as one line."""
    lines = [s.strip() for s in str(e).splitlines() if s.strip()]
    return "; ".join(lines[1:] or lines)[:300]


__all__ = ["CONFIG_LIMITS", "CheckpointItems", "one_line", "read_checkpoint", "state_dict_error"]
