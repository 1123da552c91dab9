"""The one exception family of magrs.

:class:`MagrsError` is raised by the compiled core and by the Python layer
alike; it derives from :class:`ValueError`, so ``except ValueError`` catches
every bad-input error of magrs.
"""

from __future__ import annotations

from ._core import MagrsError


class FormatError(MagrsError):
    """A file does not follow the magrs interchange formats (docs/formats.md)."""


__all__ = ["FormatError", "MagrsError"]
