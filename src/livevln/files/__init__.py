"""Files, safely: run folders written atomically (``atomic``), inputs read with a bound.

A leaf under every layer that writes or reads files (``bounded`` reads episode and instruction
files): it imports ``core.errors`` alone, so that ``world`` (episode files), ``deploy`` (a
robot's run folder and instruction files), ``eval`` and the CLI share one implementation
without importing each other.
"""
