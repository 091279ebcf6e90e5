"""Writing run folders safely: every file replaced atomically, no symbolic link followed.

Every writer of a run folder (``bench``, ``simulate --report``, ``run``, ``loopback``,
``fleet --report``, ``report``) goes through these helpers:

- ``run_folder`` and ``subfolder`` refuse a folder that is a symbolic link leading out of the
  folder that holds it (``runs/x -> /home/me/.ssh``, ``RUN/img -> /etc``), so that nothing is
  written through it; a link within (``runs/latest -> runs/b2``) is followed.
- ``write_bytes`` and ``write_text`` write a temporary file in the destination's folder and
  rename it over the destination: a link there is replaced, never written through, and a
  process killed at any moment leaves the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from livevln.core.errors import ConfigError


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would have created (mkstemp makes 0600)


def check_link(path: Path, option: str = "") -> None:
    """``path``, if it is a symbolic link, must lead inside the folder that holds it;
    ``ConfigError`` (naming ``option``, e.g. ``--out``) otherwise."""
    if not path.is_symlink():
        return
    home = path.parent.resolve()
    target = path.resolve()
    if target == home or home in target.parents:
        return
    named = f"{option} {path}" if option else str(path)
    raise ConfigError(f"{named}: a symbolic link to {target}, outside {home}; refusing to "
                      "write through it (give the folder itself)")


def run_folder(path: Path, option: str = "") -> Path:
    """``path`` checked (``check_link``) and created with its parents; returns it."""
    check_link(path, option)
    path.mkdir(parents=True, exist_ok=True)
    return path


def subfolder(run_dir: Path, name: str) -> Path:
    """``run_dir/name`` (``img``, ``logs``) checked against ``run_dir`` and created."""
    folder = run_dir / name
    check_link(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def write_bytes(path: Path, data: bytes) -> Path:
    """Replace ``path`` with ``data`` atomically (a temporary file in its folder, renamed over
    it): a symbolic link at ``path`` is replaced by the file, its target left alone."""
    return write_chunks(path, (data,))


def write_chunks(path: Path, chunks: Iterable[bytes | str]) -> Path:
    """``write_bytes`` of the pieces ``chunks`` (text in UTF-8), written as they come: a file
    larger than memory (a long run's JSON) is never held whole."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), _FILE_MODE)
            for chunk in chunks:
                fh.write(chunk.encode("utf-8") if isinstance(chunk, str) else chunk)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_text(path: Path, text: str) -> Path:
    """``write_bytes`` of ``text`` in UTF-8."""
    return write_bytes(path, text.encode("utf-8"))
