"""The terminal the CLI prints tables to: wide enough for them when output is not a terminal."""

from __future__ import annotations

import sys
from typing import Any


def make_console() -> Any:
    from rich.console import Console

    return Console(width=None if sys.stdout.isatty() else 180)
