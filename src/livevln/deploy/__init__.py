"""Deployment: the robot client of ``livevln run`` on a real robot, and what it shares with eval.

A real robot's path is core -> drivers -> adapters -> deploy: nothing here imports ``eval``,
``world`` or a plotting or ML package, at import time or later (tests/test_layers.py checks it),
so the ``[robot]`` install runs it. The helpers that evaluation needs too live here rather than
in ``eval``, because deploy may not import eval and eval may import deploy: the navigator
connection and the episode loop (``client``), the runtime settings of a motion mode
(``motion``) and the run document of a profile (``aggregate``: a field run writes the same
schema as ``bench``, so that ``livevln report`` reads both).
"""
