"""``--config FILE`` and ``--print-config``: a command's options from a flat TOML file, once for
every command that takes them (``CONFIG_COMMANDS``), not per command.

The file's keys are the commands' long option names, with dashes or underscores (``episodes``,
``time-scale`` or ``time_scale``, ``format``); a flag's value is ``true`` or ``false``, a
repeatable option's (``instruction``) a list of strings, a comma-separated one's (``runtimes``)
a string or a list; every value goes through the same check as on the command line. Options on
the command line override the file. ``--print-config`` prints the effective options as such a
file (the token itself never: it is not written anywhere) and runs nothing.

How: before argparse parses, the file's values become the command parser's defaults, each one
converted and checked by its option's own type; options the file supplies are no longer
required. A repeatable option given on the command line replaces the file's list.
"""

from __future__ import annotations

import argparse
import difflib
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from livevln import __version__
from livevln.core.errors import ConfigError

CONFIG_COMMANDS = ("run", "serve", "bench", "simulate", "fleet")
"""The commands that take ``--config`` and ``--print-config``."""

MAX_CONFIG_BYTES = 1 << 20
"""A configuration file is a few hundred bytes; one over 1 MiB is refused unread."""

_NOT_IN_FILES = {"help", "config", "print-config", "token"}
"""Options a file may not set: the token stays out of files (``token-file`` names one)."""


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """``--config`` and ``--print-config`` on one command's parser."""
    group = parser.add_argument_group(
        "configuration file",
        "a flat TOML file whose keys are this command's long option names (dashes or "
        "underscores: time-scale = 0.5, runtimes = [\"livevln\", \"blocking\"], quiet = true); "
        "options on the command line override it; paths in it are relative to the current "
        "folder; docs/configuration.md")
    group.add_argument("--config", type=Path, default=None, metavar="FILE",
                       help="read this command's options from FILE (TOML)")
    group.add_argument("--print-config", action="store_true",
                       help="print the effective options (the file's, then the command "
                            "line's) as a TOML file --config reads back, and run nothing; "
                            "the token itself is never printed")


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Each long option name, without its dashes, to its action (aliases included)."""
    names: dict[str, argparse.Action] = {}
    for action in parser._actions:
        for option in action.option_strings:
            if option.startswith("--"):
                names[option[2:]] = action
    return names


def _command_of(parser: argparse.ArgumentParser, argv: Sequence[str]
                ) -> tuple[str, argparse.ArgumentParser] | None:
    """The command named in ``argv`` and its parser, if it is one that takes ``--config``."""
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in CONFIG_COMMANDS:
        return None
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return command, action.choices[command]
    return None


def _config_path(argv: Sequence[str]) -> Path | None:
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--config", type=Path, default=None)
    known, _ = pre.parse_known_args(list(argv))
    path: Path | None = known.config
    return path


def read_config(path: Path) -> dict[str, Any]:
    """The file's table (keys as written), or a one-line ConfigError naming the file."""
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"--config {path}: over {MAX_CONFIG_BYTES >> 20} MiB: not a "
                          "configuration file")
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"--config {path}: not UTF-8 text ({exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"--config {path}: nested too deeply: not a configuration "
                          "file") from None


def _toml_kind(value: Any) -> str:
    if isinstance(value, bool):
        return "true/false"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    return type(value).__name__  # a TOML date or time


def _scalar_text(value: Any) -> str | None:
    """A TOML string or number as the command line would give it; None for anything else."""
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        return None
    return value if isinstance(value, str) else repr(value)


def _convert(parser: argparse.ArgumentParser, action: argparse.Action, value: Any,
             where: str) -> Any:
    """``value`` from the file as the parsed option: through the option's own type and choices."""
    if action.nargs == 0:  # a flag
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_toml_kind(value)}")
        return action.const if value else action.default
    if isinstance(action, argparse._AppendAction):
        items = value if isinstance(value, list) else [value]
        texts = [_scalar_text(item) for item in items]
        if not items or any(t is None for t in texts):
            raise ConfigError(f"{where}: expected a string or a list of strings, got "
                              f"{_toml_kind(value)}")
        return [_typed(parser, action, t or "", where) for t in texts]
    if action.nargs == "?" and isinstance(value, bool):
        if not value:
            return action.default
        return action.const
    if isinstance(value, list):
        texts = [_scalar_text(item) for item in value]
        if any(t is None for t in texts):
            raise ConfigError(f"{where}: a list of strings or numbers only")
        text = ",".join(t or "" for t in texts)
    else:
        scalar = _scalar_text(value)
        if scalar is None:
            raise ConfigError(f"{where}: expected a value (a string or a number), got "
                              f"{_toml_kind(value)}")
        text = scalar
    return _typed(parser, action, text, where)


def _typed(parser: argparse.ArgumentParser, action: argparse.Action, text: str,
           where: str) -> Any:
    try:
        value = parser._get_value(action, text)
        parser._check_value(action, value)
    except argparse.ArgumentError as exc:
        raise ConfigError(f"{where}: {exc.message}") from None
    return value


@dataclass(frozen=True)
class ConfigFile:
    """A ``--config`` file as read: its path, its table as written, and the parsed option
    values it set (by ``dest``)."""

    path: Path
    table: dict[str, Any]
    values: dict[str, Any]

    def describe(self) -> str:
        """``PATH: key = value, ...`` for the command line a manifest records, so that a run
        driven from a file says what the file held (it never holds the token)."""
        items = (f"{key} = {_toml_value(value) or '?'}" for key, value in self.table.items())
        return f"{self.path}: {', '.join(items)}"


def apply_config(parser: argparse.ArgumentParser, argv: Sequence[str]) -> ConfigFile | None:
    """Make ``--config FILE``'s values the defaults of its command's parser (before parsing
    ``argv``); the file as read (None without ``--config``)."""
    found = _command_of(parser, argv)
    if found is None:
        return None
    path = _config_path(argv)
    if path is None:
        return None
    command, sub = found
    table = read_config(path)
    options = _options(sub)
    values: dict[str, Any] = {}
    seen: dict[str, str] = {}  # dest -> the key that set it
    for key, value in table.items():
        name = key.replace("_", "-")
        where = f"--config {path}: key '{key}'"
        if name == "token":
            raise ConfigError(f"{where}: the token is not read from files that are shown "
                              "and copied; set token-file (a file of mode 600) or "
                              "$LIVEVLN_TOKEN")
        action = options.get(name) if name not in _NOT_IN_FILES else None
        if action is None:
            known = sorted(n for n in options if n not in _NOT_IN_FILES)
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            if isinstance(value, dict):
                raise ConfigError(f"{where}: a table, but the file is flat (this command's "
                                  "long option names as keys, no [sections])")
            raise ConfigError(f"{where}: not an option of `livevln {command}`{hint} "
                              f"(`livevln {command} --help` lists them)")
        if action.dest in seen:
            raise ConfigError(f"{where}: sets the same option as key '{seen[action.dest]}'")
        seen[action.dest] = key
        values[action.dest] = _convert(sub, action, value, where)
    for action in sub._actions:
        if action.dest in values:
            action.required = False  # supplied by the file
    sub.set_defaults(**values)
    return ConfigFile(path, table, values)


def settle_appends(parser: argparse.ArgumentParser, args: argparse.Namespace,
                   from_file: ConfigFile | None) -> None:
    """A repeatable option given on the command line replaces the file's list (argparse
    would append to it)."""
    found = _command_of(parser, [args.command])
    if found is None or from_file is None:
        return
    for action in found[1]._actions:
        if isinstance(action, argparse._AppendAction) and action.dest in from_file.values:
            value = getattr(args, action.dest)
            given = len(from_file.values[action.dest])
            if value is not None and len(value) > given:
                setattr(args, action.dest, value[given:])


# ---- --print-config: the effective options as TOML --config reads back ----------------


def _toml_value(value: Any) -> str | None:
    """One value in TOML (a string, number, true/false, or a flat list of them); None for
    a value TOML cannot hold (None: the option's default, left out)."""
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return None
        return repr(value)
    if isinstance(value, (list, tuple)):
        items = [_toml_value(v) for v in value]
        if any(i is None for i in items):
            return None
        return "[" + ", ".join(i or "" for i in items) + "]"
    return _toml_string(str(value))


def _toml_string(text: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped."""
    out = ['"']
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append({"\n": "\\n", "\t": "\\t", "\r": "\\r"}.get(ch, f"\\u{ord(ch):04x}"))
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def effective_config(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The options of ``args``'s command as a TOML text: one key per option (its first long
    name), in ``--help``'s order; options without a value (None) left out."""
    found = _command_of(parser, [args.command])
    if found is None:
        raise ConfigError(f"--print-config: `livevln {args.command}` takes no configuration "
                          "file")
    command, sub = found
    lines = [f"# livevln {command}: effective options (livevln {__version__}); read back "
             f"with `livevln {command} --config FILE`"]
    done: set[str] = set()
    for action in sub._actions:
        longs = [o[2:] for o in action.option_strings if o.startswith("--")]
        if not longs or action.dest in done or longs[0] in _NOT_IN_FILES:
            continue
        done.add(action.dest)
        value = getattr(args, action.dest, None)
        if action.nargs == 0:  # a flag: given or not
            value = value == action.const
        text = _toml_value(value)
        if text is not None:
            lines.append(f"{longs[0]} = {text}")
    if getattr(args, "token", ""):
        lines.append("# the --token given is not written: use token-file or $LIVEVLN_TOKEN")
    return "\n".join(lines) + "\n"
