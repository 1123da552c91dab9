"""Diagnosis: what physics did the simulation leave out?

:func:`diagnose` (noise floor, locate, select, simplify, report) returns a
:class:`Diagnosis`; :mod:`.report` renders report.html.
"""

from .core import Diagnosis, diagnose

__all__ = ["Diagnosis", "diagnose"]
