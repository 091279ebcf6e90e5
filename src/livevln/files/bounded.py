"""Episode and instruction files read with a bound: their size on disk and once decompressed.

A gzip file of 1 MB can decompress to 1 GiB or more; read whole, it takes that much memory
before anything checks it. ``read_bounded`` stops at the limit instead, and says which limit and
how to raise it. Nothing here imports the simulator: the robot computer's ``livevln run
--instructions FILE`` reads its files with it too.
"""

from __future__ import annotations

import gzip
import os
import zlib
from pathlib import Path

from livevln.core.errors import ConfigError, LiveVLNError

MAX_FILE_BYTES_ENV = "LIVEVLN_MAX_FILE_BYTES"
"""The environment variable that sets the limit, in bytes."""

DEFAULT_MAX_FILE_BYTES = 64 << 20
"""The most an episode or instruction file may hold once decompressed (and on disk): 64 MiB,
several times VLN-CE's R2R training split; the shipped splits are a few hundred KiB."""

_CHUNK = 1 << 20


def max_file_bytes() -> int:
    """The limit: ``$LIVEVLN_MAX_FILE_BYTES`` when set, else ``DEFAULT_MAX_FILE_BYTES``."""
    text = os.environ.get(MAX_FILE_BYTES_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_FILE_BYTES
    if not text.isdigit() or int(text) < 1:
        raise ConfigError(f"{MAX_FILE_BYTES_ENV} must be a whole number of bytes >= 1, got "
                          f"{text[:40]!r}")
    return int(text)


def _size(n: int) -> str:
    return f"{n >> 20} MiB" if n >= 1 << 20 and n % (1 << 20) == 0 else f"{n} bytes"


def too_large(path: Path | str, limit: int, compressed: bool) -> str:
    """The message for a file over ``limit``: what, the limit, and how to raise it."""
    what = "decompresses to" if compressed else "holds"
    return (f"{path} {what} more than {_size(limit)}, the limit of an episode or "
            f"instruction file (raise it with {MAX_FILE_BYTES_ENV}=BYTES)")


def read_bounded(path: Path, error: type[LiveVLNError], limit: int | None = None
                 ) -> bytearray:
    """The bytes of ``path``, decompressed when it is gzip (by its magic number, whatever its
    name), reading no more than ``limit`` (``max_file_bytes()`` by default) plus one byte:
    over it, ``error`` naming the limit and how to raise it. ``OSError`` when the file cannot
    be read; ``EOFError`` when the gzip is cut, ``gzip.BadGzipFile`` (an ``OSError``) when it
    is corrupt."""
    limit = max_file_bytes() if limit is None else limit
    with path.open("rb") as raw:
        compressed = raw.read(2) == b"\x1f\x8b"
        raw.seek(0)
        source = gzip.GzipFile(fileobj=raw, mode="rb") if compressed else raw
        out = bytearray()
        while True:
            try:
                piece = source.read(min(_CHUNK, limit + 1 - len(out)))
            except zlib.error as exc:
                raise gzip.BadGzipFile(f"corrupt gzip: {exc}") from None
            if not piece:
                return out
            out += piece
            if len(out) > limit:
                raise error(too_large(path, limit, compressed))

