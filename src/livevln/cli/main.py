"""The ``livevln`` command line: every subcommand's options, their checks, and the dispatch."""

from __future__ import annotations

import argparse
import contextlib
import io
import ipaddress
import math
import os
import re
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from livevln import __version__
from livevln.cli.console import make_console
from livevln.core.errors import ConfigError, LiveVLNError
from livevln.core.text import printable
from livevln.core.variants import VARIANT_HELP, VARIANTS
from livevln.motion.chain import MotionMode

MOTION_MODES = tuple(m.value for m in MotionMode)
BASES = ("units", "velocity")  # experiments.world_runner.BASES, without importing the world
FIELD_ROBOTS = ("http", "velocity-http", "ros2")  # experiments.field.ROBOTS
ROBOTS_EPILOG = """real robots:
  http           GET /frame (JPEG), GET /pose, POST /forward {distance_m}, /rotate
                 {angle_deg}, /stop, each answering when done (docs/deployment.md)
  velocity-http  POST /cmd_vel {v, omega} streamed at the profile's control rate, GET /odom,
                 GET /frame, POST /stop; the base's watchdog stops it when commands stop
  ros2           geometry_msgs/Twist on cmd_vel, nav_msgs/Odometry on odom,
                 sensor_msgs/CompressedImage, as a ROS 2 node (rclpy) or over Cyclone DDS
                 (docs/ros2.md)

example (two machines):
  gpu$   livevln serve --host 0.0.0.0 --token SECRET --navigator hf-qwen-vl --model DIR
  robot$ livevln run --server ws://gpu:8765 --token SECRET --robot http \\
           --robot-url http://127.0.0.1:8080 --instruction "walk to the kitchen and stop"
"""


# ---- option types: argparse refuses a bad value in one line that names the option ----


def _runtime_list(text: str) -> tuple[str, ...]:
    names = tuple(VARIANTS) if text.strip() == "all" else _names("runtime")(text)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown runtime(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}"
        )
    return names


def _names(what: str) -> Callable[[str], tuple[str, ...]]:
    """A comma-separated list of names (blank items skipped) that is not empty."""

    def parse(text: str) -> tuple[str, ...]:
        names = tuple(n.strip() for n in text.split(",") if n.strip())
        if not names:
            raise argparse.ArgumentTypeError(f"no {what} given in {text!r}")
        return names

    parse.__name__ = f"{what} list"
    return parse


def _whole(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"expected a number >= {least}, got {value}")
    return value


def _positive(text: str) -> int:
    return _whole(text, 1)


def _robot_counts(text: str) -> tuple[int, ...]:
    """``--robots``: fleet sizes, each a whole number in 1..1000."""
    counts = []
    for part in _names("fleet size")(text):
        value = _whole(part, 1)
        if value > 1000:
            raise argparse.ArgumentTypeError(f"at most 1000 robots, got {value}")
        counts.append(value)
    return tuple(sorted(set(counts)))


def _seconds(text: str) -> float:
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return value


def _fraction(text: str) -> float:
    value = _finite(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1), got {text!r}")
    return value


def _index(text: str) -> int:
    """An episode index or a count that may be 0; its upper bound is checked with the data."""
    return _whole(text, 0)


def _bounded(least: int, most: int, what: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not least <= value <= most:
            raise argparse.ArgumentTypeError(f"{what} is in {least}..{most}, got {value}")
        return value

    parse.__name__ = what
    return parse


_port = _bounded(0, 65535, "a port")
MAX_PIXELS = 8192  # the largest offscreen framebuffer side MuJoCo's GL back ends all allow
_pixels = _bounded(1, MAX_PIXELS, "an image side in pixels")
_domain_id = _bounded(0, 232, "a DDS domain id")  # ros2.domain_id's range


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _scale(text: str) -> float:
    """``--noise-scale``: a finite factor >= 0."""
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


MAX_TIME_SCALE = 100.0  # beyond, an episode of a minute takes hours: a typo, not a wish


def _time_scale(text: str) -> float:
    """``--time-scale``: wall seconds per profile second, in (0, MAX_TIME_SCALE]."""
    value = _finite(text)
    if not 0 < value <= MAX_TIME_SCALE:
        raise argparse.ArgumentTypeError(
            f"expected a number > 0 and <= {MAX_TIME_SCALE:g}, got {text!r}")
    return value


def _batch_window_ms(text: str) -> float:
    """``--batch-window-ms``: how long a request may wait for company, 0..1000 ms."""
    value = _finite(text)
    if not 0 <= value <= 1000:
        raise argparse.ArgumentTypeError(f"expected 0..1000 ms, got {text!r}")
    return value


_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def _host(text: str) -> str:
    """An IP address or a host name (RFC 1123), checked without a name lookup."""
    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        pass
    labels = text.rstrip(".").split(".")
    if all(label.isdigit() for label in labels):
        raise argparse.ArgumentTypeError(f"{text!r} is not an IPv4 address")
    if not text or len(text) > 253 or not all(_HOST_LABEL.fullmatch(x) for x in labels):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an IP address or a host name (letters, digits, '-' and '.'; "
            "0.0.0.0 listens on every interface)")
    return text


SERVER_SCHEMES = ("ws", "wss", "streamvln+http", "streamvln+https", "livevln-demo+http",
                  "livevln-demo+https", "navida+openai", "navida+openai+https")


def _server_url(text: str) -> str:
    """``--server``: a URL of a known scheme with a host and, if given, a valid port."""
    parts = urllib.parse.urlsplit(text)
    if parts.scheme not in SERVER_SCHEMES or not parts.netloc:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected ws://host:port, wss://host:port, streamvln+http://host:port, "
            "livevln-demo+http://host:port or navida+openai://host:port/v1")
    if parts.scheme.startswith("navida+openai"):  # its query (model, prefix, ...) too
        from livevln.adapters.navigators.openai_chat import chat_config

        try:
            chat_config(text)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix("--server: ")) from None
    try:
        parts.port  # noqa: B018  (parsing it is the check)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: the port must be a number in "
                                         "0..65535") from None
    if not parts.hostname:
        raise argparse.ArgumentTypeError(f"{text!r}: no host")
    return text


MAX_SCENE = 99_999  # scene ids are apt-NNNNN


def _scene_seeds(text: str) -> list[int]:
    """``--scenes``: seeds and inclusive ranges, e.g. ``0-19`` or ``3,5,8-10``."""
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo, dash, hi = part.partition("-")
        if not lo.isdigit() or (dash and not hi.isdigit()):
            raise argparse.ArgumentTypeError(
                f"{part!r} is not a seed or a range LO-HI of seeds >= 0")
        first, last = int(lo), int(hi) if dash else int(lo)
        if first > last:
            raise argparse.ArgumentTypeError(f"range {part!r} is empty (LO > HI)")
        if last > MAX_SCENE:
            raise argparse.ArgumentTypeError(f"scene seeds are in 0..{MAX_SCENE}, got {last}")
        seeds.extend(range(first, last + 1))
    if not seeds:
        raise argparse.ArgumentTypeError(f"no scene seed given in {text!r}")
    return seeds


def _runtimes_epilog() -> str:
    from livevln.adapters.timemodel.profile import builtin_profiles

    lines = ["runtimes:"]
    lines += [f"  {name:22s} {VARIANT_HELP[name]}" for name in VARIANTS]
    lines += ["", "shipped profiles: " + ", ".join(builtin_profiles()),
              "(or a path to your own .toml; format in docs/profiles.md)"]
    return "\n".join(lines)


def _motion_options(parser: argparse.ArgumentParser, continuous: str, blend: bool = False
                    ) -> None:
    """``--motion`` (and ``--blend-turns``), the same on every command that runs episodes."""
    parser.add_argument("--motion", choices=MOTION_MODES, default="discrete",
                        help="discrete: every unit starts and ends at rest (the native loops); "
                             f"continuous: {continuous} (default: discrete)")
    if blend:
        parser.add_argument("--blend-turns", action="store_true",
                            help="continuous motion: a forward run followed by a committed turn "
                                 "ends as it starts braking, so the turn starts while the base "
                                 "brakes (a corner cut of at most the braking distance)")


TABLE_FORMATS = ("table", "json", "csv", "markdown")  # experiments.tables.TABLE_FORMATS


def _format_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", choices=TABLE_FORMATS, default="table", dest="fmt",
                        help="how the tables are printed on stdout: table (fitted to the "
                             "terminal, or to COLUMNS when piped), json, csv or markdown; "
                             "other messages then go to stderr (default: table)")


TOKEN_ENV = "LIVEVLN_TOKEN"


def _token_options(parser: argparse.ArgumentParser, what: str) -> None:
    group = parser.add_argument_group(
        "token", f"{what}; from --token-file, else ${TOKEN_ENV}, else --token (which any "
                 "user of this machine can read in `ps`). It is never written to manifests "
                 "or logs.")
    group.add_argument("--token-file", type=Path, default=None, metavar="PATH",
                       help="read the token from the first line of PATH (keep it mode 600)")
    group.add_argument("--token", default="", metavar="TOKEN",
                       help=f"the token itself (visible in `ps`: prefer --token-file or "
                            f"${TOKEN_ENV})")


def _token(args: argparse.Namespace) -> str:
    """The token from --token-file, else $LIVEVLN_TOKEN, else --token ("" for none)."""
    if args.token_file is not None:
        try:
            lines = args.token_file.read_text(encoding="utf-8").splitlines()
        except OSError as exc:
            raise ConfigError(f"--token-file {args.token_file}: cannot read it "
                              f"({exc.strerror or exc})") from None
        token = lines[0].strip() if lines else ""
        if not token:
            raise ConfigError(f"--token-file {args.token_file}: its first line is empty")
        return token
    env = os.environ.get(TOKEN_ENV, "").strip()
    if env:
        return env
    if args.token:
        print(f"livevln: warning: --token is visible to every user of this machine in `ps`; "
              f"pass it with --token-file or ${TOKEN_ENV}", file=sys.stderr)
    return str(args.token)


def _scale_out(args: argparse.Namespace) -> Any:
    """``serve --ray-serve``'s ``ray_serve.ScaleOut`` (None without --ray-serve, whose other
    options then make no sense)."""
    given = {"replicas": args.replicas, "address": args.ray,
             "sessions_per_replica": args.sessions_per_replica,
             "replica_cpus": args.replica_cpus, "replica_gpus": args.replica_gpus}
    given = {name: value for name, value in given.items() if value is not None}
    if not args.ray_serve:
        if given:
            flags = ("--ray" if n == "address" else "--" + n.replace("_", "-") for n in given)
            raise ConfigError(f"{', '.join(flags)}: only with --ray-serve")
        return None
    from livevln.adapters.transport.ray_serve import ScaleOut

    return ScaleOut(host=args.host, port=args.port, cert=args.cert, key=args.key, **given)


def _quiet_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true",
                        help="no live status on stderr (the one line per episode: round, "
                             "phase, guard, latency estimate, misses, waiting so far; a line "
                             "when the server is lost and back); errors are still printed")


class _NoAbbrevParser(argparse.ArgumentParser):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="livevln",
        description="LiveVLN runtime: keep a VLN robot moving while the next plan is computed.",
    )
    parser.add_argument("--version", action="version", version=f"livevln {__version__}")
    # No abbreviations: "--tok SECRET" would pass the manifest's redaction of --token.
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=_NoAbbrevParser)

    sim = sub.add_parser(
        "simulate",
        help="timing-only benchmark of runtimes in virtual time",
        description=(
            "Run every runtime on the same seeded timing-only episodes of one or more time-model "
            "profiles, in virtual time, and print the paper's Table II layout, the waiting after "
            "the bootstrap round with the reductions against blocking, and the freshness of each "
            "unit's observation (its age, and the commanded motion since it). --report DIR adds "
            "a Pareto chart per profile (after-boot waiting against staleness) and an HTML page. "
            "Episodes that end at a limit instead of STOP are named on stderr."
        ),
        epilog=_runtimes_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sim.add_argument("--profile", "--profiles", dest="profile", type=_names("profile"),
                     default="navida-g1",
                     help="profile name(s) or .toml path(s), comma-separated (default: navida-g1)")
    sim.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                     default=tuple(VARIANTS),
                     help="comma-separated runtimes, or 'all' (default: all)")
    sim.add_argument("--episodes", type=_positive, default=40,
                     help="episodes per profile, the same for every runtime (default: 40)")
    sim.add_argument("--seed", type=int, default=0, help="seed of routes and timings (default: 0)")
    sim.add_argument("--lengths", choices=("short", "r2r"), default="short",
                     help="episode lengths: short ~30 primitives like the paper's robot runs, "
                          "r2r 40-140 (default: short)")
    _format_option(sim)
    sim.add_argument("--json", type=Path, metavar="PATH",
                     help="write results as JSON (one document, or a list for several profiles)")
    sim.add_argument("--report", type=Path, metavar="DIR", default=None,
                     help="also write a report folder: DIR/simulate.json (what --json writes), "
                          "tables.md, img/pareto-<profile>.png (after-boot waiting against "
                          "staleness per runtime, the Pareto frontier marked) and report.html; "
                          "DIR must be new, empty or an earlier simulate report (needs the "
                          "[report] extra: matplotlib)")
    _motion_options(sim, "committed units are crossed at speed (needs a profile with [motion])",
                    blend=True)

    fleet = sub.add_parser(
        "fleet",
        help="robots sharing one GPU server, in virtual time: capacity per runtime",
        description=(
            "Run N robots of each runtime on one shared server (the profile's [server]: a "
            "queue, batched passes or vLLM-style steps), each robot running timing-only "
            "episodes back to back for --duration seconds of fleet time, and print per fleet "
            "size the waiting ratio eta_wait, the waiting after the bootstrap round, misses, "
            "requests per second and the server's utilisation; then the capacity: the most "
            "robots whose eta_wait (and every smaller fleet's) stays within --eta-limit, exact to "
            "one robot (the sizes between the last one within and the next are run too). Every "
            "robot's episodes, start time and timing draws are the same for every runtime and "
            "fleet size. Every number is simulated."
        ),
        epilog=_runtimes_epilog() + "\n\nfleet profiles (with [server]): fleet-3b, fleet-7b",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fleet.add_argument("--profile", "--profiles", dest="profile", type=_names("profile"),
                       default=("fleet-7b",),
                       help="profile name(s) or .toml path(s) with a [server] table, "
                            "comma-separated (default: fleet-7b)")
    fleet.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                       default=FLEET_RUNTIMES,
                       help="comma-separated runtimes, or 'all' (default: "
                            f"{','.join(FLEET_RUNTIMES)})")
    fleet.add_argument("--robots", type=_robot_counts, default=None,
                       help="fleet sizes, comma-separated (default: 1,2,3,4,6,8,10,12,16,24,"
                            "32,48,64)")
    fleet.add_argument("--duration", type=_seconds, default=300.0, metavar="S",
                       help="fleet time per fleet size in seconds; the episodes that start "
                            "within it count, and the robots go on until those have ended "
                            "(default: 300)")
    fleet.add_argument("--eta-limit", type=_fraction, default=0.05, metavar="F",
                       help="the capacity's bound on eta_wait, in (0, 1) (default: 0.05)")
    fleet.add_argument("--seed", type=int, default=0, help="seed of routes, starts and timings "
                                                            "(default: 0)")
    fleet.add_argument("--seeds", type=_positive, default=1, metavar="K",
                       help="run every point on seeds SEED..SEED+K-1 and report their mean, "
                            "the worst seed and the capacity on every seed (default: 1)")
    fleet.add_argument("--no-refine", action="store_true",
                       help="only the sizes of --robots; by default every size between a "
                            "runtime's capacity and the next size is run too, so that the "
                            "capacity is exact")
    fleet.add_argument("--max-batch", type=_positive, default=None, metavar="K",
                       help="override the server's max_batch (1: one request at a time)")
    fleet.add_argument("--batch-window-ms", type=_batch_window_ms, default=None, metavar="MS",
                       help="override the server's batching window, 0..1000 ms")
    fleet.add_argument("--policy", choices=("fcfs", "deadline"), default=None,
                       help="override the server's policy: fcfs, or deadline (the requests "
                            "needed soonest first, as vLLM's priority scheduling)")
    fleet.add_argument("--queue-report", choices=("admission", "shared"), default=None,
                       help="override what the server's replies report as queue_s: admission "
                            "(the wait before a request's first step, as vLLM and livevln "
                            "serve report; the default) or shared (what the other requests "
                            "cost it, which no real server reports: an upper bound)")
    _format_option(fleet)
    fleet.add_argument("--json", type=Path, metavar="PATH",
                       help="write the results as JSON (one document, or a list for several "
                            "profiles): {config, runtimes: {name: {capacity, curve}}}")
    fleet.add_argument("--report", type=Path, metavar="DIR", default=None,
                       help="also write DIR/fleet.json, tables.md, img/capacity-<profile>.png "
                            "(eta_wait against robots per runtime) and report.html; DIR must be "
                            "new, empty or an earlier fleet report (needs the [report] extra)")

    bench = sub.add_parser(
        "bench",
        help="benchmark matrix on the embedded MuJoCo world (task and continuity metrics)",
        description=(
            "Run runtimes x profiles x episodes on the embedded world: generated apartments, "
            "an oracle navigator with perception noise, actuation noise. The same episodes and "
            "seeds for every runtime. Writes one JSON per profile, episodes.csv, tables.md, "
            "manifest.json and report.html into --out."
        ),
        epilog=_runtimes_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bench.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                       default=tuple(VARIANTS),
                       help="comma-separated runtimes, or 'all' (default: all)")
    bench.add_argument("--profile", "--profiles", dest="profiles", type=_names("profile"),
                       default="navida-g1,streamvln-g1",
                       help="comma-separated profile names or .toml paths "
                            "(default: navida-g1,streamvln-g1)")
    bench.add_argument("--split", default="val_unseen",
                       help="shipped split (val_seen, val_unseen) or a VLN-CE .json.gz file "
                            "(default: val_unseen)")
    bench.add_argument("--episodes", type=_positive, default=None,
                       help="use the first N episodes of the split (default: all)")
    bench.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    bench.add_argument("--workers", type=_positive, default=None,
                       help="worker processes; with --ray alone, the CPUs of the Ray instance "
                            "it starts (default: 1; with --ray alone, every core)")
    bench.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                       help="run the tasks as Ray tasks (needs the [ray] extra): alone, on a "
                            "Ray instance started on this machine and shut down after; with "
                            "ADDRESS (auto, host:6379, ray://host:10001), on that running "
                            "cluster, whose CPUs decide (no --workers) and whose nodes have "
                            "livevln[sim] installed. The results are those of a run without "
                            "--ray; only the manifest's timing, workers and ray differ")
    bench.add_argument("--out", type=Path, default=Path("runs/bench"),
                       help="run folder (default: runs/bench)")
    bench.add_argument("--noise-scale", type=_scale, default=1.0, metavar="F",
                       help="multiply every noise (pose estimate, goal grounding, actuation) by "
                            "F >= 0; 0 is a noiseless oracle (default: 1)")
    _format_option(bench)
    bench.add_argument("--report-episode", type=_index, default=0, metavar="N",
                       help="episode shown in the report's timeline and trajectory (default: 0)")
    _motion_options(bench, "committed units are crossed at speed; with --base velocity the "
                           "corner cut of --blend-turns and any collision are measured",
                    blend=True)
    bench.add_argument("--base", choices=BASES, default="units",
                       help="units: each unit is timed by the motion model and applied to "
                            "the robot at its end; velocity: the robot is a velocity base "
                            "whose control loop and physics run in virtual time (sliding "
                            "along walls, collisions from the physics; reports "
                            "path_deviation; needs a profile with [motion]) (default: units)")

    report = sub.add_parser(
        "report",
        help="rebuild tables and the HTML report of a bench run folder",
        description=(
            "Rebuild tables.md, img/ and report.html from the JSON files in RUN_DIR. A run cut "
            "at any point is read as far as it goes (a profile without its JSON from the event "
            "logs); what could not be read is said on stderr. Exits 0 when a report was built, "
            "2 when nothing of RUN_DIR could be read."
        ),
    )
    report.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                        help="a folder written by bench, demo, run or loopback (a killed run "
                             "is read up to its last complete log line)")
    report.add_argument("--episode", type=_index, default=0,
                        help="episode for the timeline and trajectory plots (default: 0)")
    report.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                        default=None,
                        help="runtimes in the timeline and trajectory plots "
                             "(default: blocking, livevln, livevln-ours)")

    episodes = sub.add_parser(
        "episodes",
        help="generate R2R-style episodes on generated apartments (VLN-CE json.gz)",
        description="Generate episodes: PER_SCENE episodes on each scene seed, saved as json.gz.",
    )
    episodes.add_argument("--scenes", type=_scene_seeds, default="0-19",
                          help="scene seeds, e.g. 0-19 or 3,5,8 (default: 0-19)")
    episodes.add_argument("--per-scene", type=_positive, default=5,
                          help="episodes per scene (default: 5)")
    episodes.add_argument("--seed", type=int, default=0, help="episode seed (default: 0)")
    episodes.add_argument("--out", type=Path, required=True, help="output .json.gz file")

    srv = sub.add_parser(
        "serve",
        help="host a navigator behind a WebSocket server (msgpack frames)",
        description=(
            "Serve a navigator to robot clients: versioned handshake, one navigator state per "
            "session, inference in worker threads, server timing in every reply, GET /healthz, "
            "graceful shutdown on SIGINT/SIGTERM. Binds 127.0.0.1 unless told otherwise."
        ),
    )
    srv.add_argument("--navigator", default="oracle",
                     help="oracle (the embedded world's), hf-qwen-vl (a Qwen2.5-VL checkpoint, "
                          "needs --model and the [hf] extra) or null (for overhead "
                          "measurements) (default: oracle)")
    srv.add_argument("--model", default=None,
                     help="hf-qwen-vl: a save_pretrained folder with model, tokenizer and "
                          "processor")
    srv.add_argument("--preset", default="navida", choices=("navida", "streamvln"),
                     help="unit grammar and horizon the navigator answers in (default: navida)")
    srv.add_argument("--host", type=_host, default="127.0.0.1",
                     help="address to listen on; 0.0.0.0 for robots on other machines (then "
                          "set --token) (default: 127.0.0.1)")
    srv.add_argument("--port", type=_port, default=8765,
                     help="TCP port, 0 picks a free one (default: 8765)")
    _token_options(srv, "require this token in every client's hello")
    tls = srv.add_argument_group("TLS (wss://)", "both or neither; clients then use wss:// "
                                 "and --ca when the certificate is not in their trust store")
    tls.add_argument("--cert", type=Path, default=None, metavar="PEM",
                     help="the server's certificate chain (PEM)")
    tls.add_argument("--key", type=Path, default=None, metavar="PEM",
                     help="the certificate's private key (PEM; keep it mode 600)")
    srv.add_argument("--profile", default=None,
                     help="simulate the model time of this profile (network + inference); "
                          "without it the oracle and null navigators answer at once, which no "
                          "robot's server does (a warning says so)")
    srv.add_argument("--time-scale", type=_time_scale, default=1.0,
                     help="multiply simulated times by this, > 0 and at most 100 (default: 1)")
    srv.add_argument("--max-frame-bytes", type=_positive, default=4 * 1024 * 1024,
                     metavar="BYTES",
                     help="largest message a client may send (default: 4194304, 4 MiB)")
    srv.add_argument("--workers", type=_positive, default=4,
                     help="inference worker threads (default: 4)")
    srv.add_argument("--max-batch", type=_positive, default=1, metavar="K",
                     help="answer up to K requests of different sessions in one forward pass "
                          "(hf-qwen-vl; 1: no batching) (default: 1)")
    srv.add_argument("--batch-window-ms", type=_batch_window_ms, default=0.0, metavar="N",
                     help="with --max-batch > 1: a request waits at most N ms (0..1000) for "
                          "others to share its pass; requests that arrive while a pass runs "
                          "join the next one anyway (default: 0)")
    scale = srv.add_argument_group(
        "scale-out on Ray Serve (needs the [serve] extra)",
        "N replicas of the navigator behind one WebSocket endpoint on --host/--port (Serve's "
        "proxy); each robot's connection stays on the replica that took it; "
        "docs/deployment.md, \"Scale-out on Ray Serve\"")
    scale.add_argument("--ray-serve", action="store_true",
                       help="serve through Ray Serve instead of one process")
    scale.add_argument("--replicas", type=_positive, default=None, metavar="N",
                       help="navigator replicas (default: 2)")
    scale.add_argument("--ray", default=None, metavar="ADDRESS",
                       help="join this running Ray cluster (auto, or its head's host:6379) "
                            "as its driver; default: a Ray instance started here")
    scale.add_argument("--sessions-per-replica", type=_positive, default=None, metavar="K",
                       help="robot connections one replica holds at once (Serve's "
                            "max_ongoing_requests; at least --max-batch) (default: 32)")
    scale.add_argument("--replica-cpus", type=_scale, default=None, metavar="C",
                       help="CPUs Ray reserves for each replica (default: 1)")
    scale.add_argument("--replica-gpus", type=_scale, default=None, metavar="G",
                       help="GPUs Ray reserves for each replica, fractions allowed "
                            "(default: 0)")

    run = sub.add_parser(
        "run",
        help="the robot client: drive a robot in real time against a navigator server",
        description=(
            "Drive a robot in real time with a runtime, against `livevln serve` (or a proxy to "
            "a navigator's own server).\n\n"
            "A real robot (--robot http, velocity-http or ros2) follows --instruction (or the\n"
            "instructions of --instructions FILE): no world is built, nothing of the simulator\n"
            "is imported, and the figures are continuity metrics (waiting, pauses, episode\n"
            "time) and the trajectory from odometry; there are no task metrics, since nothing\n"
            "knows the goal. The simulated robot (--robot sim, needs the [sim] extra) runs the\n"
            "episodes of --split in the embedded world and adds SR, SPL, nDTW.\n\n"
            "Writes a JSONL event log per episode, the bench-schema JSON and tables into --out; "
            "`livevln report` reads them. Exits 0 when every episode ended, 1 when one ended in "
            "error (a robot fault, the server lost for good; the robot halted first, the "
            "reason printed and logged), 2 on a bad option or an unreachable server, 130 on "
            "Ctrl-C (robot halted first)."
        ),
        epilog=_runtimes_epilog() + "\n\n" + ROBOTS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument("--server", required=True, type=_server_url,
                     help="ws://host:port (wss:// for TLS) of `livevln serve`, or a proxy to an "
                          "existing server: streamvln+http://host:5801 (StreamVLN's /eval_vln) "
                          "or livevln-demo+http://host:5802 (the LiveVLN demo's /get_action); "
                          "proxies run in skip mode. navida+openai://host:8000/v1 "
                          "(navida+openai+https:// for TLS): a NaVIDA-style model served by "
                          "vLLM or any OpenAI-compatible chat-completions server, frames sent "
                          "as images, the committed prefix continued by the server "
                          "(continue_final_message); the query may set model=NAME (default: "
                          "the one model GET /v1/models lists), prefix=skip (skip mode, for "
                          "servers without continue_final_message), history=N (earlier "
                          "frames sent, default 8) and max_tokens=N (default 32); the token "
                          "below is its API key, sent as a Bearer token")
    run.add_argument("--robot", choices=("sim", *FIELD_ROBOTS), default="sim",
                     help="sim: the embedded MuJoCo robot; http: a unit-level motion API; "
                          "velocity-http: the HTTP velocity API; ros2: ROS 2 cmd_vel/odom over "
                          "DDS (see below) (default: sim)")
    run.add_argument("--robot-url", default="",
                     help="base URL of the robot's HTTP API (--robot http, velocity-http)")
    ros2 = run.add_argument_group("ROS 2 (--robot ros2; docs/ros2.md)")
    ros2.add_argument("--ros2-backend", choices=("rclpy", "dds"), default=None,
                      help="rclpy: a ROS 2 node (ROS 2's rclpy, e.g. Jazzy's PyPI wheels: "
                           "the [ros2] extra), on the middleware it loads (RMW_IMPLEMENTATION); "
                           "dds: Cyclone DDS's bindings (the [robot] extra), no ROS install "
                           "(default: rclpy when it imports, else dds)")
    ros2.add_argument("--ros2-domain", type=_domain_id, default=None, metavar="ID",
                      help="DDS domain id (default: $ROS_DOMAIN_ID, else 0); the network "
                           "interface comes from $CYCLONEDDS_URI (dds) or the middleware's "
                           "settings (rclpy: ROS_AUTOMATIC_DISCOVERY_RANGE, ...)")
    ros2.add_argument("--ros2-use-sim-time", action="store_true",
                      help="rclpy: set the node's use_sim_time parameter (its clock, which "
                           "stamps --ros2-stamped commands, follows /clock)")
    ros2.add_argument("--ros2-cmd-vel", default="cmd_vel", metavar="TOPIC",
                      help="velocity command topic, geometry_msgs/Twist (default: cmd_vel)")
    ros2.add_argument("--ros2-stamped", action="store_true",
                      help="publish geometry_msgs/TwistStamped instead, stamped with this "
                           "computer's clock (rclpy: the node's, /clock with "
                           "--ros2-use-sim-time): what diff_drive_controller reads on ~/cmd_vel "
                           "(Humble and Iron by default, use_stamped_vel: true; Jazzy always); "
                           "plain Twist only with use_stamped_vel: false, on "
                           "~/cmd_vel_unstamped")
    ros2.add_argument("--ros2-odom", default="odom", metavar="TOPIC",
                      help="odometry topic, nav_msgs/Odometry (default: odom)")
    ros2.add_argument("--ros2-image", default="camera/image_raw/compressed", metavar="TOPIC",
                      help="camera topic, sensor_msgs/CompressedImage (JPEG); '' for none "
                           "(default: camera/image_raw/compressed)")
    run.add_argument("--instruction", action="append", default=None, metavar="TEXT",
                     help="a real robot's instruction; repeat for several episodes")
    run.add_argument("--instructions", type=Path, default=None, metavar="FILE",
                     help="a real robot's instructions: one per line, or a VLN-CE .json(.gz) "
                          "whose instruction texts are used")
    run.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                     default=("livevln",), help="runtime(s), comma-separated (default: livevln)")
    run.add_argument("--profile", default="navida-g1",
                     help="the navigator's grammar, the sensing time the guard budgets for and "
                          "the robot's [motion] limits (default: navida-g1)")
    run.add_argument("--split", default="val_unseen",
                     help="--robot sim: shipped split or a VLN-CE .json.gz file "
                          "(default: val_unseen)")
    run.add_argument("--episodes", type=_positive, default=3,
                     help="--robot sim: the first N episodes of the split (default: 3)")
    run.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    run.add_argument("--time-scale", type=_time_scale, default=1.0,
                     help="wall seconds per profile second: below 1 runs faster than real "
                          "time, for simulated robots and tests; at most 100 (default: 1, real "
                          "speed); a `livevln serve --profile` at another scale is refused")
    run.add_argument("--reconnect-s", type=_seconds, default=30.0, metavar="S",
                     help="ws:// and wss://: a lost server is waited for this long, the robot "
                          "halted and its rounds late, not failed (a server restarting, its "
                          "model reloading); past it the episode ends in error (default: 30)")
    _token_options(run, "the token the server requires, if any (navida+openai: the API key, "
                        "sent as 'Authorization: Bearer')")
    run.add_argument("--ca", type=Path, default=None, metavar="PEM",
                     help="wss:// only: verify the server against this CA bundle (a "
                          "self-signed server's own certificate) instead of the system's "
                          "trust store")
    run.add_argument("--step-limit", type=_positive, default=500,
                     help="primitive steps after which an episode is ended (default: 500)")
    _format_option(run)
    _quiet_option(run)
    run.add_argument("--out", type=Path, default=Path("runs/run"),
                     help="run folder: JSON, tables and logs/ (default: runs/run)")
    _motion_options(run, "a velocity robot crosses committed units at speed (needs a profile "
                         "with [motion]; --robot sim, velocity-http or ros2)")

    loop = sub.add_parser(
        "loopback",
        help="start a server and a client on this machine and compare with virtual time",
        description=(
            "Start `livevln serve` in a child process on a free loopback port, run the client "
            "in real time for the runtimes and episodes, then run the same episodes and seeds "
            "in virtual time and print both side by side."
        ),
    )
    loop.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                      default=("blocking", "livevln"),
                      help="runtimes, comma-separated (default: blocking,livevln)")
    loop.add_argument("--profile", default="navida-g1",
                      help="time model of the server and the robot (default: navida-g1)")
    loop.add_argument("--episodes", type=_positive, default=3,
                      help="val_unseen episodes per runtime (default: 3)")
    loop.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    loop.add_argument("--time-scale", type=_time_scale, default=0.2,
                      help="shorten every duration by this factor, > 0 and at most 100 "
                           "(default: 0.2)")
    _quiet_option(loop)
    loop.add_argument("--out", type=Path, default=Path("runs/loopback"),
                      help="run folder (default: runs/loopback)")
    _motion_options(loop, "committed units are crossed at speed, in real time by a velocity "
                          "base and in the virtual-time comparison")

    tiny = sub.add_parser(
        "tiny-model",
        help="build a tiny random Qwen2.5-VL checkpoint for smoke tests (needs the [hf] extra)",
        description=(
            "Build and save a ~200k-parameter Qwen2.5-VL with a tokenizer trained on the spot "
            "(nothing is downloaded). --train-steps teaches it to answer in the NaVIDA "
            "grammar (well-formed, random actions) so that it can drive a robot end to end."
        ),
    )
    tiny.add_argument("--out", type=Path, required=True, help="folder to write the model to")
    tiny.add_argument("--train-steps", type=_index, default=0,
                      help="teaching steps on the NaVIDA grammar (default: 0, random weights)")
    tiny.add_argument("--seed", type=int, default=0, help="weights seed (default: 0)")

    render = sub.add_parser(
        "render",
        help="save what the robot sees at an episode's start: RGB and depth PNGs",
        description="Render the start view of one episode (RGB, and depth scaled 0-5 m).",
    )
    render.add_argument("--split", default="val_unseen", help="split (default: val_unseen)")
    render.add_argument("--episode", type=_index, default=0, help="episode index (default: 0)")
    render.add_argument("--width", type=_pixels, default=640,
                        help=f"pixels, 1..{MAX_PIXELS} (default: 640)")
    render.add_argument("--height", type=_pixels, default=480,
                        help=f"pixels, 1..{MAX_PIXELS} (default: 480)")
    render.add_argument("--out", type=Path, default=Path("runs/frames"),
                        help="output folder (default: runs/frames)")

    demo = sub.add_parser(
        "demo",
        help="the main job: a short bench of the paper's runtimes on navida-g1",
        description=(
            "A short bench on the embedded world (blocking vs livevln vs the paper's ablations "
            "and the peers on navida-g1, a handful of val_unseen episodes), printed as tables, "
            "with the HTML report under --out."
        ),
    )
    demo.add_argument("--episodes", type=_positive, default=10,
                      help="val_unseen episodes (default: 10)")
    demo.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    demo.add_argument("--workers", type=_positive, default=2,
                      help="worker processes (default: 2)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"),
                      help="run folder (default: runs/demo)")
    return parser


# ---- output paths: checked before any work starts, nothing created -------------------------


def _nearest_existing(path: Path) -> Path:
    """``path`` or the nearest of its parents that exists (the rest is created when written)."""
    probe = path
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    return probe


def _probe_write(folder: Path, option: str, shown: Path) -> None:
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise ConfigError(f"{option} {shown}: cannot write in {folder} "
                          f"({exc.strerror or exc})") from None


def check_folder(path: Path, option: str) -> None:
    """``path`` is a folder this process can write into, or can create."""
    probe = _nearest_existing(path)
    if not probe.is_dir():
        which = "" if probe == path else f"{probe} "
        raise ConfigError(f"{option} {path}: {which}is a file, not a folder")
    _probe_write(probe, option, path)


def check_file(path: Path, option: str, kind: str, ours: Callable[[bytes], bool]) -> None:
    """``path`` is a file this process can write, and not a file of another kind (``ours``
    tells one from the first bytes; an empty file is anyone's)."""
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a folder, not a file")
    if path.is_file():
        try:
            with path.open("rb") as fh:
                head = fh.read(64)
        except OSError as exc:
            raise ConfigError(f"{option} {path}: cannot read it ({exc.strerror})") from None
        if head and not ours(head):
            raise ConfigError(f"{option} {path}: exists and is not {kind}; refusing to "
                              "overwrite it")
    probe = _nearest_existing(path.parent)
    if not probe.is_dir():
        raise ConfigError(f"{option} {path}: {probe} is a file, not a folder")
    _probe_write(probe, option, path)


def _is_json(head: bytes) -> bool:
    return head.lstrip()[:1] in (b"{", b"[")


def _is_gzip(head: bytes) -> bool:
    return head[:2] == b"\x1f\x8b"


SIMULATE_REPORT_MARK = "simulate.json"  # experiments.report.SIMULATE_JSON


def _is_simulate_json(head: bytes) -> bool:
    """The start of what simulate --json writes: a document (or a list of them) whose
    "config" comes first."""
    return _is_json(head) and b'"config"' in head


FLEET_REPORT_MARK = "fleet.json"  # experiments.fleet.FLEET_JSON


def check_report_folder(path: Path, option: str, mark_name: str = SIMULATE_REPORT_MARK,
                        command: str = "simulate") -> None:
    """``path`` is a folder this process can write into, or can create, and, if it exists and
    holds anything, an earlier ``<command> --report`` folder (its ``mark_name`` says so): any
    other folder is refused rather than overwritten."""
    check_folder(path, option)
    if not path.is_dir() or not any(path.iterdir()):
        return
    mark = path / mark_name
    try:
        with mark.open("rb") as fh:
            head = fh.read(256)
    except OSError:
        head = b""
    if not (mark.is_file() and _is_simulate_json(head)):
        raise ConfigError(f"{option} {path}: exists and is not a {command} report (no "
                          f"{mark_name} written by `livevln {command}`); refusing to "
                          "overwrite it")


OUT_FOLDERS = ("bench", "demo", "run", "loopback", "render", "tiny-model")


def check_links(path: Path, option: str) -> None:
    """Neither ``path`` nor its ``img/`` and ``logs/`` is a symbolic link leading out of the
    folder that holds it: nothing is ever written through one (``experiments.files``)."""
    from livevln.experiments.files import check_link

    check_link(path, option)
    for sub in ("img", "logs"):
        check_link(path / sub)


def check_outputs(args: argparse.Namespace) -> None:
    """Every path a command writes, checked at once: a bad one fails before any work."""
    if args.command in OUT_FOLDERS:
        check_links(args.out, "--out")
        check_folder(args.out, "--out")
    elif args.command == "simulate":
        if args.json is not None:
            check_file(args.json, "--json", "a JSON file", _is_json)
        if args.report is not None:
            from livevln.adapters.extras import require

            require("matplotlib", "simulate --report")
            check_links(args.report, "--report")
            check_report_folder(args.report, "--report")
    elif args.command == "fleet":
        if args.json is not None:
            check_file(args.json, "--json", "a JSON file", _is_json)
        if args.report is not None:
            from livevln.adapters.extras import require

            require("matplotlib", "fleet --report")
            check_links(args.report, "--report")
            check_report_folder(args.report, "--report", FLEET_REPORT_MARK, "fleet")
    elif args.command == "episodes":
        check_file(args.out, "--out", "a gzip episode file", _is_gzip)
    elif args.command == "report":
        if not args.run_dir.is_dir():
            what = "is a file" if args.run_dir.exists() else "does not exist"
            raise ConfigError(f"RUN_DIR {args.run_dir} {what}: expected a run folder written "
                              "by bench, demo, run or loopback")
        check_links(args.run_dir, "RUN_DIR")
        check_folder(args.run_dir, "RUN_DIR")


FLEET_RUNTIMES = ("blocking", "livevln", "rtc-freeze", "lerobot-async", "livevln-adaptive",
                  "livevln-fleet")

DEMO_RUNTIMES = ("blocking", "blocking-more-rounds", "livevln", "livevln-no-tail",
                 "livevln-fixed", "lerobot-async", "rtc-freeze", "livevln-ours")


def _render(split: str, index: int, width: int, height: int, out: Path) -> int:
    import numpy as np
    from PIL import Image

    from livevln.world.episodes import check_start, load_episodes
    from livevln.world.sim import World

    episodes = load_episodes(split)
    if not 0 <= index < len(episodes):
        raise ConfigError(f"--episode must be in 0..{len(episodes) - 1} (the episodes of "
                          f"{split}), got {index}")
    episode = episodes[index]
    world = World.from_seed(episode.scene_seed, width=width, height=height)
    import mujoco  # only now: importing livevln.world chose its OpenGL platform first

    try:
        check_start(episode, world)
        rgb, depth = world.render(episode.start)
    except mujoco.FatalError as exc:  # the GL back end refused the framebuffer
        raise ConfigError(f"--width {width} --height {height}: cannot render at this size "
                          f"here ({exc})") from None
    finally:
        world.close()
    from livevln.experiments.files import run_folder, write_bytes

    run_folder(out, "--out")
    assert depth is not None
    scaled = np.clip(depth / 5.0, 0.0, 1.0)
    near_bright = (255 * (1.0 - scaled)).astype(np.uint8)
    for name, pixels in (("rgb.png", rgb), ("depth.png", near_bright)):
        png = io.BytesIO()
        Image.fromarray(pixels).save(png, format="PNG")
        write_bytes(out / name, png.getvalue())
    raw = io.BytesIO()
    np.save(raw, depth)
    write_bytes(out / "depth_m.npy", raw.getvalue())
    print(f"{episode.episode_id}: {episode.instruction}")
    print(f"wrote {out}/rgb.png, {out}/depth.png (near = bright, 5 m = black), depth_m.npy")
    return 0


def _bench(runtimes: tuple[str, ...], profiles: Sequence[str], split: str,
           episodes: int | None, seed: int, workers: int | None, out: Path,
           report_episode: int, command: str, noise_scale: float = 1.0,
           motion: str = "discrete", base: str = "units", blend_turns: bool = False,
           fmt: str = "table", ray: str | None = None) -> int:
    from rich.progress import Progress, TaskID

    from livevln.experiments.bench import BenchConfig, run_bench, write_run
    from livevln.experiments.motion import parse_mode
    from livevln.experiments.report import build_report
    from livevln.experiments.tables import render_tables, tables_for
    from livevln.experiments.world_runner import scaled_noise
    from livevln.world.episodes import check_episodes, load_episodes

    chosen = load_episodes(split)[: episodes]
    n_eps = len(chosen)
    if report_episode >= n_eps:
        raise ConfigError(f"--report-episode must be in 0..{n_eps - 1} (the episodes run), "
                          f"got {report_episode}")
    check_episodes(chosen)
    console = make_console(stderr=fmt != "table")
    if workers is None and ray is None:
        workers = 1
    elif workers is None and ray == "local":  # a Ray instance started here: every core
        workers = os.cpu_count() or 1
    # a joined Ray cluster: its CPUs decide (BenchConfig refuses --workers N > 1 there)
    config = BenchConfig(runtimes=runtimes, profiles=tuple(profiles), split=split,
                         episodes=episodes, seed=seed, workers=workers or 1,
                         blend_turns=blend_turns, world=scaled_noise(noise_scale),
                         motion=parse_mode(motion), base=base, ray=ray)
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("bench", total=len(runtimes) * len(profiles) * n_eps)

        def advance(n: int, task: TaskID = task) -> None:
            bar.advance(task, n)

        docs, timing = run_bench(config, advance)
    manifest = {"command": command, "livevln_version": __version__,
                "config": {"runtimes": list(runtimes), "profiles": list(profiles),
                           "split": split, "episodes": n_eps, "seed": seed,
                           "workers": workers, "ray": ray, "noise_scale": noise_scale,
                           "motion": motion, "blend_turns": blend_turns, "base": base}}
    write_run(out, docs, timing, manifest)
    render_tables([t for doc in docs.values() for t in tables_for(doc)], fmt, make_console())
    html_path = build_report(out, docs, manifest, episode=report_episode)
    console.print(
        f"{timing['episodes']:.0f} episodes in {timing['wall_s']:.1f} s with "
        f"{timing['workers']:.0f} worker(s){' on Ray' if ray else ''}: "
        f"{timing['episodes_per_s']:.2f} episodes/s, "
        f"{timing['episodes_per_s_per_worker']:.2f} per worker")
    console.print(f"results in {out}/ (JSON per profile, episodes.csv, tables.md); "
                  f"report: {html_path}")
    return 0


def _report(run_dir: Path, episode: int, runtimes: tuple[str, ...] | None) -> int:
    """``livevln report``: what can be read of the run is rebuilt and what cannot is said (on
    stderr); 0 when a report was built, 2 (an error) when nothing of the run can be read."""
    from livevln.experiments.bench import load_run
    from livevln.experiments.report import build_report

    docs, manifest = load_run(run_dir)
    indices = sorted({ep["episode"] for doc in docs.values()
                      for entry in doc["runtimes"].values() for ep in entry["episodes"]})
    if indices and episode not in indices:
        raise ConfigError(f"--episode must be one of the run's episodes "
                          f"({_spans(indices)}), got {episode}")
    ran = {name for doc in docs.values() for name in doc["runtimes"]}
    if runtimes is not None and not ran & set(runtimes):
        raise ConfigError(f"--runtimes: none of {', '.join(runtimes)} is in the run (it has "
                          f"{', '.join(sorted(ran))})")
    figures: list[str] = []
    path = build_report(run_dir, docs, manifest, episode=episode, runtimes=runtimes,
                        notes=figures)
    for note in [*manifest.get("notes", []), *figures]:
        # A run folder may come from anywhere: its notes' control characters are escaped.
        print(f"livevln report: note: {printable(str(note))}", file=sys.stderr)
    print(f"report rebuilt: {path}")
    return 0


def _spans(indices: list[int]) -> str:
    """0,1,2,5 as '0..2, 5'."""
    spans: list[list[int]] = []
    for i in indices:
        if spans and i == spans[-1][1] + 1:
            spans[-1][1] = i
        else:
            spans.append([i, i])
    return ", ".join(f"{a}..{b}" if b > a else f"{a}" for a, b in spans)


def _simulate(profiles: Sequence[str], runtimes: tuple[str, ...], episodes: int, seed: int,
              lengths: str, json_path: Path | None, motion: str = "discrete",
              blend_turns: bool = False, fmt: str = "table", report: Path | None = None,
              command: str = "livevln simulate") -> int:
    from rich.progress import Progress, TaskID

    from livevln.adapters.timemodel.profile import load_profile
    from livevln.experiments.motion import blended, parse_mode
    from livevln.experiments.simulate import (
        SimulateConfig,
        simulate_profile,
        unfinished,
        write_documents,
    )
    from livevln.experiments.tables import render_tables, tables_for

    console = make_console(stderr=fmt != "table")
    loaded = [blended(load_profile(p), blend_turns) for p in profiles]
    config = SimulateConfig(runtimes=runtimes, episodes=episodes, seed=seed, lengths=lengths,
                            motion=parse_mode(motion))
    docs: list[dict[str, Any]] = []
    started = time.perf_counter()
    with Progress(console=console, transient=True) as bar:
        for profile in loaded:
            task = bar.add_task(profile.name, total=len(runtimes) * episodes)

            def advance(n: int, task: TaskID = task) -> None:
                bar.advance(task, n)

            docs.append(simulate_profile(profile, config, advance))
    elapsed = time.perf_counter() - started
    render_tables([t for doc in docs for t in tables_for(doc)], fmt, make_console())
    n_eps = len(loaded) * len(runtimes) * episodes
    console.print(f"{n_eps} episodes in {elapsed:.2f} s of wall time "
                  f"({1000 * elapsed / n_eps:.2f} ms per episode)")
    for line in unfinished(docs):
        print(f"livevln simulate: warning: {line}", file=sys.stderr)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        write_documents(json_path, docs)  # in pieces: the episodes streamed from disk
        console.print(f"results written to {json_path}")
    if report is not None:
        from livevln.experiments.report import build_simulate_report

        notes: list[str] = []
        html_path = build_simulate_report(report, docs, command, notes)
        for note in notes:
            print(f"livevln simulate: note: {note}", file=sys.stderr)
        console.print(f"report in {report}/ (simulate.json, tables.md, img/): {html_path}")
    return 0


def _run(args: argparse.Namespace, command: str) -> int:
    """``livevln run``: a real robot follows instructions; the simulated one runs episodes."""
    from livevln.cli import deploy

    given = bool(args.instruction or args.instructions)
    if args.robot == "sim":
        if given:
            raise ConfigError("--instruction and --instructions are for real robots (--robot "
                              "http, velocity-http or ros2): the simulated robot runs the "
                              "episodes of --split")
        return deploy.run(args.server, args.runtimes, args.profile, args.split, args.episodes,
                          args.seed, args.time_scale, _token(args), args.out, command,
                          step_limit=args.step_limit, motion=args.motion, fmt=args.fmt,
                          quiet=args.quiet, ca=args.ca, reconnect_s=args.reconnect_s)
    from livevln.experiments.field import load_instructions

    instructions = tuple(args.instruction or ())
    if args.instructions is not None:
        instructions += load_instructions(args.instructions)
    ros2: dict[str, Any] = {"cmd_vel_topic": args.ros2_cmd_vel, "odom_topic": args.ros2_odom,
                            "image_topic": args.ros2_image, "cmd_vel_stamped": args.ros2_stamped}
    if args.ros2_domain is not None:
        ros2["domain_id"] = args.ros2_domain
    if args.ros2_backend is not None:
        ros2["backend"] = args.ros2_backend
    if args.ros2_use_sim_time:
        ros2["use_sim_time"] = True
    return deploy.run_field(args.server, args.runtimes, args.profile, instructions,
                            args.robot, args.robot_url, ros2, args.seed, args.time_scale,
                            _token(args), args.out, command, args.step_limit, args.motion,
                            fmt=args.fmt, quiet=args.quiet, ca=args.ca,
                            reconnect_s=args.reconnect_s)


def _redacted(argv: Sequence[str]) -> str:
    """The command line for manifests, without the value of ``--token``."""
    out: list[str] = []
    hide = False
    for arg in argv:
        if hide:
            out.append("***")
        elif arg.startswith("--token="):
            out.append("--token=***")
        else:
            out.append(arg)
        hide = arg == "--token"
    return "livevln " + " ".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit code. SIGTERM and SIGHUP stop every command but ``serve``
    (which stops on its own terms) as Ctrl-C does (``cli.signals``): 130, 143, 129."""
    from livevln.cli.signals import stop_signals

    parser = build_parser()
    args = parser.parse_args(argv)
    with contextlib.nullcontext() if args.command == "serve" else stop_signals():
        code = _dispatch(parser, args, argv)
    _settle_streams()
    return code


def _settle_streams() -> None:
    """Flush stdout and stderr; one that cannot be written any more (a terminal hung up, a
    closed pipe) is pointed at /dev/null, so that the interpreter's own flush at exit does not
    turn the exit code into 120."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            try:
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, stream.fileno())
                os.close(devnull)
            except (OSError, ValueError):
                pass


def _dispatch(parser: argparse.ArgumentParser, args: argparse.Namespace,
              argv: Sequence[str] | None) -> int:
    command = _redacted(argv if argv is not None else sys.argv[1:])  # for manifests
    try:
        check_outputs(args)
        if args.command == "simulate":
            return _simulate(args.profile, args.runtimes, args.episodes, args.seed, args.lengths,
                             args.json, args.motion, args.blend_turns, args.fmt, args.report,
                             command)
        if args.command == "fleet":
            from livevln.cli.fleet import fleet

            return fleet(args, command)
        if args.command == "bench":
            return _bench(args.runtimes, args.profiles, args.split, args.episodes, args.seed,
                          args.workers, args.out, args.report_episode,
                          command, args.noise_scale, args.motion, args.base,
                          args.blend_turns, args.fmt, args.ray)
        if args.command == "demo":
            return _bench(DEMO_RUNTIMES, ("navida-g1",), "val_unseen", args.episodes, args.seed,
                          args.workers, args.out, 0, "livevln demo")
        if args.command == "report":
            return _report(args.run_dir, args.episode, args.runtimes)
        if args.command in ("serve", "run", "loopback"):
            from livevln.cli import deploy

            if args.command == "serve":
                return deploy.serve(args.navigator, args.preset, args.host, args.port,
                                    _token(args), args.profile, args.time_scale,
                                    args.max_frame_bytes, args.workers, args.model,
                                    cert=args.cert, key=args.key,
                                    batch_window_s=args.batch_window_ms / 1000,
                                    max_batch=args.max_batch, scale_out=_scale_out(args))
            if args.command == "run":
                return _run(args, command)
            return deploy.loopback(args.runtimes, args.profile, args.episodes, args.seed,
                                   args.time_scale, args.out, command, args.motion,
                                   args.quiet)
        if args.command == "tiny-model":
            from livevln.adapters.navigators.hf_qwen import save_tiny_model

            path = save_tiny_model(args.out, seed=args.seed, train_steps=args.train_steps)
            print(f"tiny Qwen2.5-VL written to {path}; serve it with: livevln serve "
                  f"--navigator hf-qwen-vl --model {path}")
            return 0
        if args.command == "render":
            return _render(args.split, args.episode, args.width, args.height, args.out)
        if args.command == "episodes":
            from livevln.world.episodes import generate_split, save_episodes

            made = generate_split(args.scenes, args.per_scene, args.seed)
            save_episodes(made, args.out)
            print(f"{len(made)} episodes written to {args.out}")
            return 0
    except LiveVLNError as exc:
        print(f"livevln: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file or folder the checks could not foresee (a full disk, say)
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"livevln: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:  # an optional package this command needs
        from livevln.adapters.extras import EXTRAS, missing_extra

        if (exc.name or "").split(".")[0] not in EXTRAS:
            raise
        print(f"livevln: error: {missing_extra(exc.name or 'a package', args.command)}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP: 130, 143, 129
        from livevln.cli.signals import exit_code

        with contextlib.suppress(OSError):
            print("livevln: interrupted", file=sys.stderr)
        return exit_code(exc)
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
