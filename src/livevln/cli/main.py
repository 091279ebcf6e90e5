"""The ``livevln`` command line: the parser assembled from the command modules, and the dispatch."""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import sys
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

from livevln import __version__
from livevln.cli import (
    bench,
    demo,
    episodes,
    export,
    fleet,
    loopback,
    profile,
    render,
    report,
    run,
    serve,
    simulate,
    tiny_model,
)
from livevln.cli.config import (
    CONFIG_COMMANDS,
    ConfigFile,
    add_config_options,
    apply_config,
    effective_config,
    settle_appends,
)
from livevln.cli.options import BASES
from livevln.cli.outputs import check_outputs
from livevln.core.errors import LiveVLNError

__all__ = ["BASES", "build_parser", "main"]

COMMANDS: tuple[ModuleType, ...] = (simulate, fleet, bench, report, episodes, serve, run,
                                    loopback, profile, tiny_model, render, demo, export)
"""The command modules, in the order ``livevln --help`` lists them: each adds its parser
(``add_parser``) and runs its command (``dispatch``)."""

HANDLERS: dict[str, Callable[[argparse.Namespace, str], int]] = {
    "simulate": simulate.dispatch, "fleet": fleet.dispatch, "bench": bench.dispatch,
    "report": report.dispatch, "episodes": episodes.dispatch, "serve": serve.dispatch,
    "run": run.dispatch, "loopback": loopback.dispatch, "tiny-model": tiny_model.dispatch,
    "render": render.dispatch, "demo": demo.dispatch, "profile": profile.dispatch,
    "export": export.dispatch,
}
"""Each command's entry point: (its arguments, the redacted command line) -> exit code."""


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
    for module in COMMANDS:
        module.add_parser(sub)
    for name in CONFIG_COMMANDS:
        add_config_options(sub.choices[name])
    return parser


def _redacted(argv: Sequence[str]) -> str:
    """The command line for manifests, as a shell would take it back (``shlex.quote``: an
    ``--instruction`` of several words keeps its quotes), without the value of ``--token``."""
    out: list[str] = []
    hide = False
    for arg in argv:
        if hide:
            out.append("***")
        elif arg.startswith("--token="):
            out.append("--token=***")
        else:
            out.append(shlex.quote(arg))
        hide = arg == "--token"
    return " ".join(["livevln", *out])


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit code. SIGTERM and SIGHUP stop every command but ``serve``
    (which stops on its own terms) as Ctrl-C does (``cli.signals``): 130, 143, 129."""
    from livevln.cli.signals import stop_signals

    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        from_file = apply_config(parser, argv)  # --config FILE: the command's defaults
    except LiveVLNError as exc:
        print(f"livevln: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    settle_appends(parser, args, from_file)
    if getattr(args, "print_config", False):
        sys.stdout.write(effective_config(parser, args))
        _settle_streams()
        return 0
    with contextlib.nullcontext() if args.command == "serve" else stop_signals():
        code = _dispatch(parser, args, argv, from_file)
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
              argv: Sequence[str] | None, from_file: ConfigFile | None = None) -> int:
    command = _redacted(argv if argv is not None else sys.argv[1:])  # for manifests
    if from_file is not None:  # what the file held, after a shell comment's mark
        command += f"  # {from_file.describe()}"
    try:
        check_outputs(args)
        handler = HANDLERS.get(args.command)
        if handler is not None:
            return handler(args, command)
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
