"""Output paths, checked before any work starts, nothing created: every path a command writes."""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from livevln.core.errors import ConfigError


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


SIMULATE_REPORT_MARK = "simulate.json"  # eval.report.SIMULATE_JSON


def _is_simulate_json(head: bytes) -> bool:
    """The start of what simulate --json writes: a document (or a list of them) whose
    "config" comes first."""
    return _is_json(head) and b'"config"' in head


FLEET_REPORT_MARK = "fleet.json"  # eval.fleet.FLEET_JSON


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


BENCH_COMMANDS = ("livevln bench", "livevln demo")
"""How the command line in a bench folder's manifest.json starts (demo runs a bench too)."""


def bench_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest.json of an earlier bench (or demo) run in ``path``, or None when the folder
    holds none (no manifest, not one bench wrote, or a symbolic link)."""
    mark = path / "manifest.json"
    if mark.is_symlink() or not mark.is_file():
        return None
    try:
        with mark.open("rb") as fh:
            raw = fh.read(1 << 20)
        manifest = json.loads(raw)
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict):
        return None
    command = manifest.get("command")
    if not (isinstance(command, str) and command.startswith(BENCH_COMMANDS)):
        return None
    return dict(manifest)


def check_bench_folder(path: Path, force: bool) -> None:
    """``bench --out``: new, empty, or an earlier bench run's folder that ``--force`` lets it
    replace; any other folder is refused rather than written into."""
    check_folder(path, "--out")
    if not path.is_dir() or not any(path.iterdir()):
        return
    if bench_manifest(path) is None:
        raise ConfigError(f"--out {path}: exists and is not a bench run (no manifest.json "
                          "written by `livevln bench`); refusing to write into it: pass a new "
                          "or empty folder")
    if not force:
        raise ConfigError(f"--out {path}: holds an earlier bench run; pass --force to replace "
                          "it (the files it wrote are removed once the new run is done) or a "
                          "new --out")


OUT_FOLDERS = ("bench", "demo", "run", "loopback", "render", "tiny-model")


def check_links(path: Path, option: str) -> None:
    """Neither ``path`` nor its ``img/`` and ``logs/`` is a symbolic link leading out of the
    folder that holds it: nothing is ever written through one (``files.atomic``)."""
    from livevln.files.atomic import check_link

    check_link(path, option)
    for sub in ("img", "logs"):
        check_link(path / sub)


def check_outputs(args: argparse.Namespace) -> None:
    """Every path a command writes, checked at once: a bad one fails before any work."""
    if args.command in OUT_FOLDERS:
        check_links(args.out, "--out")
        if args.command == "bench":
            check_bench_folder(args.out, args.force)
        else:
            check_folder(args.out, "--out")
    elif args.command in ("simulate", "fleet"):
        if args.json is not None:
            check_file(args.json, "--json", "a JSON file", _is_json)
        if args.report is not None:
            from livevln.adapters.extras import require

            require("matplotlib", f"{args.command} --report")
            check_links(args.report, "--report")
            if args.command == "fleet":
                check_report_folder(args.report, "--report", FLEET_REPORT_MARK, "fleet")
            else:
                check_report_folder(args.report, "--report")
    elif args.command == "episodes":
        check_file(args.out, "--out", "a gzip episode file", _is_gzip)
    elif args.command == "report":
        if not args.run_dir.is_dir():
            what = "is a file" if args.run_dir.exists() else "does not exist"
            raise ConfigError(f"RUN_DIR {args.run_dir} {what}: expected a run folder written "
                              "by bench, demo, run or loopback")
        check_links(args.run_dir, "RUN_DIR")
        check_folder(args.run_dir, "RUN_DIR")
