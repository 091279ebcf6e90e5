"""Action units: validation, merging, dropping steps, truncation at STOP."""

import pytest

from livevln.core.units import (
    FORWARD,
    LEFT,
    STOP,
    ActionUnit,
    Kind,
    drop_steps,
    expand,
    merge_runs,
    truncate_at_stop,
)


def test_unit_validation_and_text() -> None:
    assert str(ActionUnit(Kind.FORWARD, 3)) == "forward 75 cm"
    assert str(ActionUnit(Kind.TURN_LEFT, 2)) == "turn left 30 degree"
    assert str(STOP) == "stop"
    assert ActionUnit(Kind.STOP, 5).steps == 0
    with pytest.raises(ValueError, match=r"steps must be in 1\.\.3"):
        ActionUnit(Kind.FORWARD, 4)
    with pytest.raises(ValueError):
        ActionUnit(Kind.TURN_RIGHT, 0)
    with pytest.raises(TypeError):
        ActionUnit("forward", 1)  # type: ignore[arg-type]


def test_merge_runs_caps_at_max() -> None:
    prims = [FORWARD] * 5 + [LEFT] * 2 + [STOP]
    merged = merge_runs(prims, 3)
    assert merged == [ActionUnit(Kind.FORWARD, 3), ActionUnit(Kind.FORWARD, 2),
                      ActionUnit(Kind.TURN_LEFT, 2), STOP]
    assert expand(merged) == prims


def test_drop_steps_splits_a_unit() -> None:
    units = [ActionUnit(Kind.FORWARD, 3), LEFT, STOP]
    kept, dropped = drop_steps(units, 2)
    assert dropped == [ActionUnit(Kind.FORWARD, 2)]
    assert kept == [FORWARD, LEFT, STOP]
    kept, dropped = drop_steps(units, 10)
    assert kept == [STOP]  # STOP is never dropped
    assert expand(dropped) == [FORWARD] * 3 + [LEFT]


def test_truncate_at_stop_discards_after_stop() -> None:
    assert truncate_at_stop([FORWARD, STOP, LEFT]) == (FORWARD, STOP)
    assert truncate_at_stop([FORWARD, LEFT]) == (FORWARD, LEFT)
