"""Action grammars of real navigators: parse model text into units (never raising), render back."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar, Protocol

from livevln.core.units import MAX_STEPS, STOP, ActionUnit, Kind


@dataclass(frozen=True, slots=True)
class Parsed:
    """What could be read: the units, and whether text was left that could not be."""

    units: tuple[ActionUnit, ...]
    complete: bool  # False: something unreadable followed (or nothing was readable)
    rest: str = ""  # the unreadable remainder

    @property
    def readable(self) -> bool:
        """Usable by the runtime: at least one unit and nothing unreadable before STOP."""
        return bool(self.units) and (self.complete or self.units[-1].is_stop)


class Grammar(Protocol):
    name: str
    description: str  # the answer's syntax in a sentence, for a prompt (the ``$grammar`` field)

    def parse(self, text: str) -> Parsed: ...

    def render(self, units: tuple[ActionUnit, ...], *, trailing: bool = False) -> str:
        """The exact training syntax; ``trailing`` ends it as a prefix the model continues."""
        ...


def _steps(value: float, size: float) -> int | None:
    steps = round(value / size)
    return min(MAX_STEPS, steps) if steps >= 1 else None


def _sign(kind: Kind) -> str:
    return "left" if kind is Kind.TURN_LEFT else "right"


# ---- StreamVLN: symbols run together ----------------------------------------------------------


class StreamVLNGrammar:
    """``"↑↑←STOP"``: STOP | ↑ | ← | →, one primitive each; an empty answer means STOP."""

    name = "streamvln"
    description = ("a run of action symbols: ↑ (forward 25 cm), ← (turn left 15 degrees), "
                   "→ (turn right 15 degrees), STOP to stop; for example ↑↑←")
    _TOKENS = (("STOP", STOP), ("↑", ActionUnit(Kind.FORWARD)),
               ("←", ActionUnit(Kind.TURN_LEFT)), ("→", ActionUnit(Kind.TURN_RIGHT)))

    def parse(self, text: str) -> Parsed:
        if not isinstance(text, str):
            return Parsed((), False, repr(text)[:80])
        if not text.strip():
            return Parsed((STOP,), True)  # StreamVLN's convention
        units: list[ActionUnit] = []
        i = 0
        while i < len(text):
            if text[i].isspace():
                i += 1
                continue
            for token, unit in self._TOKENS:
                if text.startswith(token, i):
                    units.append(unit)
                    i += len(token)
                    break
            else:
                return Parsed(tuple(units), False, text[i:])
            if units[-1].is_stop:
                break
        return Parsed(tuple(units), True)

    def render(self, units: tuple[ActionUnit, ...], *, trailing: bool = False) -> str:
        symbol = {Kind.FORWARD: "↑", Kind.TURN_LEFT: "←", Kind.TURN_RIGHT: "→", Kind.STOP: "STOP"}
        return "".join(symbol[p.kind] for u in units for p in u.primitives())


# ---- NaVIDA: sub-actions with magnitudes, joined by ", " --------------------------------------


class NaVIDAGrammar:
    """``"forward 75 cm, turn left 30 degree, forward 25 cm"``; at most 3 sub-actions; a
    sub-action expands to min(3, round(value / 25)) forward or min(3, round(value / 15)) turn
    steps."""

    name = "navida"
    max_units = 3
    description = ("up to 3 actions joined by \", \": forward N cm (N a multiple of 25, at most "
                   "75), turn left N degree or turn right N degree (N a multiple of 15, at most "
                   "45), stop; for example forward 50 cm, turn left 30 degree")
    _SUB = re.compile(
        r"\s*(?:(?P<fwd>forward)\s+(?P<cm>\d+(?:\.\d+)?)\s*cm"
        r"|turn\s+(?P<side>left|right)\s+(?P<deg>\d+(?:\.\d+)?)\s*degrees?"
        r"|(?P<stop>stop))\s*", re.IGNORECASE)

    def parse(self, text: str) -> Parsed:
        if not isinstance(text, str):
            return Parsed((), False, repr(text)[:80])
        units: list[ActionUnit] = []
        pos = 0
        text = text.rstrip()
        while pos < len(text) and len(units) < self.max_units:
            m = self._SUB.match(text, pos)
            unit = self._unit(m) if m else None
            if m is None or unit is None:
                return Parsed(tuple(units), False, text[pos:])
            units.append(unit)
            pos = m.end()
            if unit.is_stop:
                return Parsed(tuple(units), True)
            if pos < len(text):
                if text[pos] != ",":
                    return Parsed(tuple(units), False, text[pos:])
                pos += 1
        rest = text[pos:].strip(" ,")
        return Parsed(tuple(units), not rest, rest)

    @staticmethod
    def _unit(m: re.Match[str]) -> ActionUnit | None:
        if m.group("stop"):
            return STOP
        if m.group("fwd"):
            steps = _steps(float(m.group("cm")), 25.0)
            return None if steps is None else ActionUnit(Kind.FORWARD, steps)
        steps = _steps(float(m.group("deg")), 15.0)
        kind = Kind.TURN_LEFT if m.group("side").lower() == "left" else Kind.TURN_RIGHT
        return None if steps is None else ActionUnit(kind, steps)

    def render(self, units: tuple[ActionUnit, ...], *, trailing: bool = False) -> str:
        parts = []
        for u in units:
            if u.kind is Kind.FORWARD:
                parts.append(f"forward {25 * u.steps} cm")
            elif u.is_stop:
                parts.append("stop")
            else:
                parts.append(f"turn {_sign(u.kind)} {15 * u.steps} degree")
        text = ", ".join(parts)
        return text + "," if trailing and parts else text


# ---- Uni-NaVid: words -------------------------------------------------------------------------


class UniNaVidGrammar:
    """``"forward forward left stop"``: one primitive per word."""

    name = "uninavid"
    description = ("words separated by spaces, one step each: forward (25 cm), left (15 "
                   "degrees), right (15 degrees), stop; for example forward forward left")
    _WORDS: ClassVar[dict[str, ActionUnit]] = {
        "forward": ActionUnit(Kind.FORWARD), "left": ActionUnit(Kind.TURN_LEFT),
        "right": ActionUnit(Kind.TURN_RIGHT), "stop": STOP}

    def parse(self, text: str) -> Parsed:
        if not isinstance(text, str):
            return Parsed((), False, repr(text)[:80])
        units: list[ActionUnit] = []
        words = text.replace(",", " ").split()
        for i, word in enumerate(words):
            unit = self._WORDS.get(word.lower().strip("."))
            if unit is None:
                return Parsed(tuple(units), False, " ".join(words[i:]))
            units.append(unit)
            if unit.is_stop:
                break
        return Parsed(tuple(units), bool(units))

    def render(self, units: tuple[ActionUnit, ...], *, trailing: bool = False) -> str:
        names = {Kind.FORWARD: "forward", Kind.TURN_LEFT: "left", Kind.TURN_RIGHT: "right",
                 Kind.STOP: "stop"}
        return " ".join(names[p.kind] for u in units for p in u.primitives())


# ---- NaVILA and NaVid: one sentence ----------------------------------------------------------


class SentenceGrammar:
    """``"The next action is move forward 75 cm"`` / ``"turn left 30 degrees"`` / ``"stop"``:
    one unit per answer; values snap to whole steps (NaVILA: 25 cm and 15 degrees; NaVid turns
    in 30 degree steps)."""

    _FWD = re.compile(r"(?:move\s+)?forward\s+(\d+(?:\.\d+)?)\s*(?:cm|centimet(?:er|re)s?)",
                      re.IGNORECASE)
    _TURN = re.compile(r"turn\s+(left|right)\s+(\d+(?:\.\d+)?)\s*(?:degrees?|deg)",
                       re.IGNORECASE)
    _STOP = re.compile(r"\bstop\b", re.IGNORECASE)
    _LEAD = "The next action is "

    def __init__(self, name: str, turn_deg: float) -> None:
        self.name = name
        self.turn_deg = turn_deg
        step = f"{turn_deg:g}"
        self.description = (f"one action in a sentence: The next action is move forward N cm "
                            f"(N a multiple of 25), turn left N degrees or turn right N degrees "
                            f"(N a multiple of {step}), or stop")

    def parse(self, text: str) -> Parsed:
        if not isinstance(text, str):
            return Parsed((), False, repr(text)[:80])
        found: list[tuple[int, ActionUnit | None]] = []
        if m := self._FWD.search(text):
            steps = _steps(float(m.group(1)), 25.0)
            found.append((m.start(), None if steps is None else ActionUnit(Kind.FORWARD, steps)))
        if m := self._TURN.search(text):
            steps = _steps(float(m.group(2)), self.turn_deg)
            kind = Kind.TURN_LEFT if m.group(1).lower() == "left" else Kind.TURN_RIGHT
            found.append((m.start(), None if steps is None else ActionUnit(kind, steps)))
        if m := self._STOP.search(text):
            found.append((m.start(), STOP))
        if not found:
            return Parsed((), False, text)
        _, unit = min(found, key=lambda f: f[0])  # the first action the sentence names
        if unit is None:
            return Parsed((), False, text)
        return Parsed((unit,), True)

    def render(self, units: tuple[ActionUnit, ...], *, trailing: bool = False) -> str:
        if not units:
            return self._LEAD if trailing else ""
        u = units[0]
        if u.kind is Kind.FORWARD:
            action = f"move forward {25 * u.steps} cm"
        elif u.is_stop:
            action = "stop"
        else:
            action = f"turn {_sign(u.kind)} {round(self.turn_deg * u.steps)} degrees"
        return self._LEAD + action


GRAMMARS: dict[str, Grammar] = {
    "streamvln": StreamVLNGrammar(),
    "navida": NaVIDAGrammar(),
    "uninavid": UniNaVidGrammar(),
    "navila": SentenceGrammar("navila", 15.0),
    "navid": SentenceGrammar("navid", 30.0),
}


def grammar(name: str) -> Grammar:
    if name not in GRAMMARS:
        raise KeyError(f"unknown grammar {name!r}; known: {', '.join(GRAMMARS)}")
    return GRAMMARS[name]
