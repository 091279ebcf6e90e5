"""``livevln export``: a recorded episode in a format robotics tools read (MCAP, for
Foxglove)."""

from __future__ import annotations

import argparse
from pathlib import Path

from livevln.cli.options import _index

MCAP_MAGIC = b"\x89MCAP0\r\n"


def _is_mcap(head: bytes) -> bool:
    return head.startswith(MCAP_MAGIC)


def check_mcap(path: Path, option: str, why: str) -> None:
    """``path`` can be written as an MCAP file (an existing file of another kind is refused),
    and the ``mcap`` package is installed."""
    from livevln.adapters.extras import require
    from livevln.cli.outputs import check_file

    require("mcap", why)
    check_file(path, option, "an MCAP file", _is_mcap)


EPILOG = """channels (JSON-encoded, the schemas Foxglove renders without configuration):
  /livevln/rounds   livevln.Round            one per round, at its reply: its five timestamps,
                                             latencies, guard and tail
  /livevln/units    livevln.Unit             one per issued unit, at its issue: kind, steps,
                                             role (guard, tail, backup), source round
  /livevln/log      foxglove.Log             the timeline: sensed, reply, handoff (a pause is a
                                             warning), each unit, halts, the episode's end
  /livevln/pose     foxglove.PoseInFrame     the robot in frame "world"
  /tf               foxglove.FrameTransform  world -> base_link (the 3D panel follows it)
  /livevln/path     foxglove.PosesInFrame    the whole path driven, once at the end
  /livevln/speed    livevln.Velocity         measured (or modelled) v and omega
  /livevln/cmd_vel  livevln.Velocity         commanded v and omega (velocity robots)
  /livevln/camera   foxglove.CompressedImage the frame each round sensed (JPEG)

Times: a real-time run's wall clock (next to the robot's own bags), 0 for a virtual-time
bench episode. A world episode (bench, demo, run --robot sim) is replayed in its world for
timed poses and camera frames (the [sim] extra); a real robot's export has its path only:
record it with `livevln run --record-mcap FILE` for poses, speeds, commands and frames.

example:
  livevln bench --runtimes livevln --profiles navida-g1 --episodes 1 --out runs/b1
  livevln export runs/b1 --mcap runs/b1/ep0.mcap     (open it in Foxglove)
"""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``export``'s options."""
    export = sub.add_parser(
        "export",
        help="write one episode of a run as an MCAP recording (Foxglove)",
        description=(
            "Write one episode of RUN (a folder written by bench, demo, run or loopback, or one "
            "JSONL event log of run's logs/) as an MCAP file: rounds and units as timeline "
            "events, poses, speeds, commanded velocity and camera frames, in schemas Foxglove "
            "reads, to scrub it next to the robot's own recordings. Needs the [mcap] extra. "
            "Exits 0 when the file was written, 2 on a bad RUN or option (nothing written)."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    export.add_argument("run", type=Path, metavar="RUN",
                        help="a run folder, or an event log (RUN/logs/*.jsonl)")
    export.add_argument("--mcap", type=Path, required=True, metavar="FILE",
                        help="the MCAP file to write (replaced if it is one)")
    export.add_argument("--profile", default=None,
                        help="a run folder's profile (default: its first)")
    export.add_argument("--runtime", default=None,
                        help="a run folder's runtime (default: its first)")
    export.add_argument("--episode", type=_index, default=None, metavar="N",
                        help="a run folder's episode, from 0 (default: its first)")
    export.add_argument("--no-frames", dest="frames", action="store_false",
                        help="leave out the camera frames a world episode's replay renders "
                             "(a smaller file, written faster)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    from livevln.eval.mcap_export import export_mcap

    check_mcap(args.mcap, "--mcap", "livevln export --mcap")
    done = export_mcap(args.run, args.mcap, profile=args.profile, runtime=args.runtime,
                       episode=args.episode, frames=args.frames)
    for note in done.notes:
        print(f"livevln export: {note}")
    total = sum(done.counts.values())
    print(f"wrote {args.mcap}: {done.label}, {done.duration_s:.2f} s, {total} messages")
    for topic, count in sorted(done.counts.items()):
        print(f"  {topic:<18} {count:>6}")
    return 0
