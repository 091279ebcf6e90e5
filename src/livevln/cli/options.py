"""The options that several commands share: argparse types that refuse a bad value in one
line naming the option, and the option groups (--motion, --format, --token, --quiet).

The types keep their leading underscore: argparse names a type by its ``__name__`` in some
messages, which stay as they were when these lived in ``cli.main``.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import os
import re
import sys
import urllib.parse
from collections.abc import Callable
from pathlib import Path

from livevln.core.errors import ConfigError
from livevln.core.variants import ALIASES, VARIANT_HELP, VARIANTS, canonical
from livevln.motion.chain import MotionMode

MOTION_MODES = tuple(m.value for m in MotionMode)
BASES = ("units", "velocity")  # eval.world_runner.BASES, without importing the world
FIELD_ROBOTS = ("http", "velocity-http", "ros2")  # deploy.field.ROBOTS
FLOOR = "floor"  # eval.floor.FLOOR, without importing eval


# ---- option types: argparse refuses a bad value in one line that names the option ----


def _runtime_list(text: str) -> tuple[str, ...]:
    names = (tuple(VARIANTS) if text.strip() == "all"
             else tuple(canonical(n) for n in _names("runtime")(text)))
    unknown = [n for n in names if n not in VARIANTS and n != FLOOR]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown runtime(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)} "
            f"(and {FLOOR})"
        )
    return names


def _floor_option(parser: argparse.ArgumentParser) -> None:
    """``--no-floor``: the floor row (instant inference) is added to every run unless asked."""
    parser.add_argument("--no-floor", dest="floor", action="store_false",
                        help=f"leave out the '{FLOOR}' row: livevln on the same episodes with "
                             "every latency zero (the physical floor of this robot and "
                             "navigator), run by default so that every table shows each "
                             "runtime's T_episode / floor")


def with_floor(runtimes: tuple[str, ...], floor: bool) -> tuple[str, ...]:
    """``runtimes`` with the floor last (once) when ``floor``; without it, as given."""
    if not floor:
        return runtimes
    return (*(n for n in runtimes if n != FLOOR), FLOOR)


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
    lines += [f"  {FLOOR:22s} livevln on the profile with every latency zero (same robot, same "
              "episodes): the episode time no scheduler can beat; added unless --no-floor"]
    lines += [f"  {old:22s} the old name of {new}" for old, new in ALIASES.items()]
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


TABLE_FORMATS = ("table", "json", "csv", "markdown")  # eval.tables.TABLE_FORMATS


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
        warn_if_readable(args.token_file)
        return token
    env = os.environ.get(TOKEN_ENV, "").strip()
    if env:
        return env
    if args.token:
        print(f"livevln: warning: --token is visible to every user of this machine in `ps`; "
              f"pass it with --token-file or ${TOKEN_ENV}", file=sys.stderr)
    return str(args.token)


def warn_if_readable(path: Path) -> None:
    """One line on stderr when other users may read ``path`` (a token, a key): its mode lets
    its group or others read or write it, as ssh warns of a private key."""
    try:
        mode = path.stat().st_mode & 0o777
    except OSError:
        return
    if mode & 0o077:
        print(f"livevln: warning: {path} is mode {mode:03o}: other users of this machine may "
              f"read the token in it; chmod 600 {path}", file=sys.stderr)


def _quiet_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true",
                        help="no live status on stderr (the one line per episode: round, "
                             "phase, guard, latency estimate, misses, waiting so far; a line "
                             "when the server is lost and back); errors are still printed")
