"""Episode records streamed to disk as they finish, so that a run's memory does not grow with its
episodes: a JSONL spool of episode entries, the documents' lazy ``episodes`` read back from it,
and the documents written as JSON in pieces (the same text ``json.dumps`` writes).

``simulate`` and ``bench`` append each episode's entry (its metrics, rounds, units, path) to an
``EpisodeSpool`` the moment it is done and keep only a ``MetricTable`` row of it
(``aggregate.py``); a document's ``runtimes.<name>.episodes`` is then a ``SpooledEpisodes``, a
sequence that reads its entries back from the spool when asked. ``iter_json`` writes a document
(or a list of them) with its spooled episodes streamed one at a time.
"""

from __future__ import annotations

import json
import re
import tempfile
from array import array
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, overload


class EpisodeSpool:
    """A JSONL file of episode entries, one a line (``json.dumps`` of the entry), in a temporary
    file that is gone when the spool is closed or collected; an entry is read back by the byte
    offset ``append`` returned. JSON round-trips an entry's text exactly (floats by ``repr``);
    tuples come back as lists."""

    def __init__(self, directory: Path | None = None) -> None:
        # held open for the spool's life (closed by close(), or when collected)
        self._file: IO[bytes] = tempfile.TemporaryFile(  # noqa: SIM115
            dir=directory, prefix="livevln-spool-", suffix=".jsonl")
        self._end = 0

    def append(self, entry: dict[str, Any]) -> int:
        """Write ``entry`` as a line; returns its offset."""
        line = json.dumps(entry).encode("utf-8") + b"\n"
        offset = self._end
        self._file.seek(offset)
        self._file.write(line)
        self._end += len(line)
        return offset

    def append_line(self, line: bytes) -> int:
        """Write an entry already in JSON (``json.dumps`` of it, with or without its newline);
        returns its offset."""
        offset = self._end
        self._file.seek(offset)
        self._file.write(line if line.endswith(b"\n") else line + b"\n")
        self._end = self._file.tell()
        return offset

    def line(self, offset: int) -> bytes:
        """The JSON text of the entry at ``offset`` (without its newline)."""
        self._file.seek(offset)
        return self._file.readline().rstrip(b"\n")

    def read(self, offset: int) -> dict[str, Any]:
        """The entry at ``offset``."""
        entry: dict[str, Any] = json.loads(self.line(offset))
        return entry

    @property
    def size(self) -> int:
        """Bytes written."""
        return self._end

    def close(self) -> None:
        self._file.close()


class SpooledEpisodes(Sequence[dict[str, Any]]):
    """A runtime's episode entries, in order, read from an ``EpisodeSpool`` when asked: in
    memory, one offset (8 bytes) per episode. Equal to a list of the same entries (as JSON
    reads them back); each read parses its line again (a fresh dict, so changing it changes
    nothing here). Not a list: ``json.dumps(doc)`` of a document holding one needs
    ``default=list`` (all in memory), or ``iter_json(doc)`` (in pieces)."""

    def __init__(self, spool: EpisodeSpool, offsets: Iterable[int],
                 names: Iterable[str] = ()) -> None:
        self.spool = spool
        self.offsets = array("q", offsets)
        self.metric_names = tuple(names)
        """Every metric name an episode has, in first-seen order (so that a reader of the
        names need not read the episodes)."""

    def __len__(self) -> int:
        return len(self.offsets)

    @overload
    def __getitem__(self, index: int) -> dict[str, Any]: ...

    @overload
    def __getitem__(self, index: slice) -> list[dict[str, Any]]: ...

    def __getitem__(self, index: int | slice) -> dict[str, Any] | list[dict[str, Any]]:
        if isinstance(index, slice):
            return [self.spool.read(o) for o in self.offsets[index]]
        return self.spool.read(self.offsets[index])

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for offset in self.offsets:
            yield self.spool.read(offset)

    def lines(self) -> Iterator[bytes]:
        """Each entry's JSON text, as ``json.dumps`` wrote it."""
        for offset in self.offsets:
            yield self.spool.line(offset)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, SpooledEpisodes | list | tuple):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other,
                                                                          strict=True))
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]  # mutable-like, as a list

    def __repr__(self) -> str:
        return f"SpooledEpisodes({len(self)} episodes)"


_MARK = "\x00livevln-spooled:{}\x00"
_MARK_JSON = re.compile(r'"\\u0000livevln-spooled:(\d+)\\u0000"')


def iter_json(payload: Any, indent: int | None = None) -> Iterator[str]:
    """``json.dumps(payload, indent=indent)`` in pieces, the same text, with every
    ``SpooledEpisodes`` in it written as the list of its entries, one entry at a time (never
    all of them in memory). Without ``indent`` an entry's line is copied as the spool holds it."""
    spooled: list[SpooledEpisodes] = []

    def marked(obj: Any) -> Any:  # the containers copied, each spooled list a mark
        if isinstance(obj, SpooledEpisodes):
            spooled.append(obj)
            return _MARK.format(len(spooled) - 1)
        if isinstance(obj, dict):
            return {k: marked(v) for k, v in obj.items()}
        if isinstance(obj, list | tuple):
            return [marked(v) for v in obj]
        return obj

    text = json.dumps(marked(payload), indent=indent)
    if not spooled:
        yield text
        return
    at = 0
    for found in _MARK_JSON.finditer(text):
        yield text[at:found.start()]
        episodes = spooled[int(found.group(1))]
        line_start = text.rfind("\n", 0, found.start()) + 1
        depth = len(text[line_start:found.start()]) - len(text[line_start:found.start()]
                                                          .lstrip(" "))
        yield from _list_pieces(episodes, indent, depth)
        at = found.end()
    yield text[at:]


def _list_pieces(episodes: SpooledEpisodes, indent: int | None, depth: int) -> Iterator[str]:
    """The list of ``episodes`` as ``json.dumps`` writes it at a line indented by ``depth``."""
    if not len(episodes):
        yield "[]"
        return
    if indent is None:
        yield "["
        for i, line in enumerate(episodes.lines()):
            yield (", " if i else "") + line.decode("utf-8")
        yield "]"
        return
    pad = "\n" + " " * (depth + indent)
    yield "["
    for i, entry in enumerate(episodes):
        yield ("," if i else "") + pad + json.dumps(entry, indent=indent).replace("\n", pad)
    yield "\n" + " " * depth + "]"


def iter_documents(docs: Sequence[dict[str, Any]]) -> Iterator[str]:
    """What ``livevln simulate --json`` writes, in pieces: one document, or a list for several
    profiles (indented by one space)."""
    payload: Any = docs[0] if len(docs) == 1 else list(docs)
    return iter_json(payload, indent=1)
