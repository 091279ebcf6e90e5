"""Evaluation: timing-only and world episodes, benchmarks, fleets, aggregation, tables, report.

Above ``deploy`` (and never the other way): eval measures what deploy runs, so it reuses the
robot client's pieces (``deploy.client``, the runtime settings of ``deploy.motion``, the run
document of ``deploy.aggregate``) and adds what a real robot never needs: the embedded world,
virtual time, benchmark matrices, plots. ``realtime`` runs the world's episodes against a
navigator server (``livevln run --robot sim``, ``loopback``); ``served`` registers the world's
oracle with ``livevln serve``.
"""
