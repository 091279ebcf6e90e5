"""The terminal the CLI prints tables to: the terminal's width, or ``COLUMNS`` when piped.

In a terminal rich measures the window (and honours ``COLUMNS`` itself). When the output is a
pipe or a file there is no window: ``COLUMNS`` is honoured if it is a positive integer (a user
who pipes with ``COLUMNS=80`` gets 80-column output), else the width is ``PIPED_WIDTH``. Tables
fit whatever width this gives (``livevln.eval.tables.to_rich`` splits a wide one).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from typing import Any

PIPED_WIDTH = 180
"""Output width when stdout is not a terminal and ``COLUMNS`` is unset or not a number."""


def console_width(environ: Mapping[str, str], isatty: bool) -> int | None:
    """The width to give rich's Console: None in a terminal (rich measures it), else
    ``COLUMNS`` when it is a positive integer, else ``PIPED_WIDTH``."""
    if isatty:
        return None
    columns = environ.get("COLUMNS", "").strip()
    if columns.isdigit() and int(columns) > 0:
        return int(columns)
    return PIPED_WIDTH


def make_console(stderr: bool = False) -> Any:
    """The console for stdout, or for stderr (progress and messages while stdout carries
    machine-readable tables: ``--format json|csv|markdown``)."""
    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    return Console(width=console_width(os.environ, stream.isatty()), stderr=stderr)
