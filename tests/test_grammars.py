"""Action grammars: render then parse gives the units back; garbage never raises or invents."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from livevln.adapters.grammars import GRAMMARS, grammar
from livevln.core.units import STOP, ActionUnit, Kind, expand

MOVES = st.sampled_from([Kind.FORWARD, Kind.TURN_LEFT, Kind.TURN_RIGHT])
prims = st.lists(MOVES.map(lambda k: ActionUnit(k, 1)), min_size=1, max_size=6)
merged = st.lists(st.builds(ActionUnit, MOVES, st.integers(1, 3)), min_size=1, max_size=3)


def with_stop(units: st.SearchStrategy, room: int) -> st.SearchStrategy:
    return st.tuples(units, st.booleans()).map(
        lambda p: (*p[0][: room - 1], STOP) if p[1] else tuple(p[0]))


@settings(max_examples=300)
@given(units=with_stop(prims, 6))
def test_symbol_and_word_grammars_round_trip(units: tuple[ActionUnit, ...]) -> None:
    for name in ("streamvln", "uninavid"):
        g = grammar(name)
        parsed = g.parse(g.render(units))
        assert parsed.complete and parsed.units == units


@settings(max_examples=300)
@given(units=with_stop(merged, 3))
def test_navida_round_trips_with_merged_steps(units: tuple[ActionUnit, ...]) -> None:
    g = grammar("navida")
    text = g.render(units)
    parsed = g.parse(text)
    assert parsed.complete and parsed.units == units, text


@given(unit=st.one_of(st.builds(ActionUnit, MOVES, st.integers(1, 3)), st.just(STOP)))
def test_sentence_grammars_round_trip(unit: ActionUnit) -> None:
    for name in ("navila", "navid"):
        g = grammar(name)
        assert g.parse(g.render((unit,))).units == (unit,)


def test_known_answers() -> None:
    assert grammar("streamvln").parse("↑↑←STOP↑").units == (
        ActionUnit(Kind.FORWARD), ActionUnit(Kind.FORWARD), ActionUnit(Kind.TURN_LEFT), STOP)
    assert grammar("streamvln").parse("").units == (STOP,)  # StreamVLN: empty means STOP
    navida = grammar("navida").parse("forward 75 cm, turn left 30 degree, forward 25 cm")
    assert navida.units == (ActionUnit(Kind.FORWARD, 3), ActionUnit(Kind.TURN_LEFT, 2),
                            ActionUnit(Kind.FORWARD, 1))
    assert grammar("navida").parse("forward 100 cm").units == (ActionUnit(Kind.FORWARD, 3),)
    assert grammar("navida").render((ActionUnit(Kind.FORWARD, 2), ActionUnit(Kind.TURN_LEFT, 2)),
                                    trailing=True) == "forward 50 cm, turn left 30 degree,"
    assert grammar("uninavid").parse("forward forward left stop").units[-1] == STOP
    assert grammar("navila").parse("The next action is move forward 75 cm.").units == (
        ActionUnit(Kind.FORWARD, 3),)
    assert grammar("navila").parse("The next action is turn right 44 degrees").units == (
        ActionUnit(Kind.TURN_RIGHT, 3),)  # snapped to 45
    assert grammar("navid").parse("turn left 30 degrees").units == (ActionUnit(Kind.TURN_LEFT),)


@pytest.mark.parametrize(("name", "text", "expected"), [
    ("streamvln", "↑↑ banana →", 2),
    ("navida", "forward 50 cm, fly to the moon, stop", 1),
    ("navida", "forward 0 cm", 0),  # a zero move is not an action
    ("uninavid", "forward jump forward", 1),
    ("navila", "I think we should dance", 0),
])
def test_garbage_after_a_readable_prefix(name: str, text: str, expected: int) -> None:
    parsed = grammar(name).parse(text)
    assert len(parsed.units) == expected and not parsed.complete
    assert not parsed.readable or expected > 0


ALPHABET = st.sampled_from([*"↑←→ STOPstopforwardturnleftright0123456789cmdegree,.!?\n\t",
                            "\x00", "é", "🤖", "STOP", "forward 25 cm", "turn left 15 degree"])


@settings(max_examples=400)
@given(text=st.one_of(st.text(), st.lists(ALPHABET, max_size=30).map("".join)))
def test_fuzz_never_raises_and_never_invents(text: str) -> None:
    for g in GRAMMARS.values():
        parsed = g.parse(text)
        assert all(isinstance(u, ActionUnit) for u in parsed.units)
        stops = [i for i, u in enumerate(parsed.units) if u.is_stop]
        assert not stops or stops[0] == len(parsed.units) - 1  # nothing after STOP
        if g.name == "streamvln" and text.strip():
            # Every unit read is a symbol in the text, in order: none invented.
            assert len(expand(parsed.units)) <= sum(text.count(s) for s in "↑←→") + text.count(
                "STOP")
        if g.name in ("navida", "uninavid"):
            rendered = g.render(parsed.units)
            assert len(parsed.units) <= len(text.split(",")) + len(text.split())
            assert not parsed.units or rendered  # re-renderable


@given(garbage=st.binary())
def test_non_text_input_is_unreadable_not_a_crash(garbage: bytes) -> None:
    for g in GRAMMARS.values():
        parsed = g.parse(garbage)  # type: ignore[arg-type]
        assert parsed.units == () and not parsed.readable
