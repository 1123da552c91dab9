"""The ``magrs`` command line: the only users of argparse; nothing imports it."""

from .main import main

__all__ = ["main"]
