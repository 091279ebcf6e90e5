"""What the core records while it runs: one RoundRecord per inference round, one per issued unit."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from livevln.core.events import Outcome, Role
from livevln.core.units import ActionUnit


@dataclass(slots=True)
class RoundRecord:
    """The five client-side timestamps of a round (paper Sec. II-A) and what the round did.

    ``t_sense`` is when the observation was captured; ``l_si`` = t_recv - t_sense is the
    sense-and-inference latency the budget covers. ``t_empty``/``t_issue``/``t_done`` stay
    None for a round none of whose units ever ran.
    """

    round: int
    t_sense: float
    pending: int  # units in the request's pending prefix
    t_send: float | None = None
    t_recv: float | None = None
    t_empty: float | None = None
    t_issue: float | None = None
    t_done: float | None = None
    n_units: int = 0  # units in the reply, after truncation at STOP
    guard: int = 0  # units released at handoff (or queued, for replacing runtimes)
    tail: int = 0  # units held as the revisable tail
    psi: float | None = None  # budget in force when this reply was split
    dropped_steps: int = 0  # primitive steps dropped because backups or old units filled them
    agreed: bool | None = None  # whether the dropped steps matched what actually ran
    failed: str | None = None  # why the round produced no usable reply
    applied: bool = False  # its continuation took effect (released at handoff, or queued)
    late: bool | None = None  # sensed under a guard: whether the guard ran out before the reply
    hedge_of: int | None = None  # a hedge: the round it asked again for

    @property
    def l_si(self) -> float | None:
        return None if self.t_recv is None else self.t_recv - self.t_sense

    @property
    def l_infer(self) -> float | None:
        if self.t_recv is None or self.t_send is None:
            return None
        return self.t_recv - self.t_send

    @property
    def l_gap(self) -> float | None:
        if self.t_issue is None or self.t_empty is None:
            return None
        return self.t_issue - self.t_empty

    @property
    def l_exec(self) -> float | None:
        if self.t_done is None or self.t_issue is None:
            return None
        return self.t_done - self.t_issue

    @property
    def l_total(self) -> float | None:
        if self.t_done is None or self.t_empty is None:
            return None
        return self.t_done - self.t_empty

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for name in ("l_si", "l_infer", "l_gap", "l_exec", "l_total"):
            out[name] = getattr(self, name)
        return out


@dataclass(slots=True)
class UnitRecord:
    """One issued unit: what, why, from which round, and when it ran."""

    seq: int
    unit: ActionUnit
    role: Role
    source_round: int
    t_issue: float
    t_obs: float  # capture time of the observation behind it (for staleness)
    t_done: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "unit": str(self.unit),
            "kind": self.unit.kind.value,
            "steps": self.unit.steps,
            "role": self.role.value,
            "source_round": self.source_round,
            "t_issue": self.t_issue,
            "t_obs": self.t_obs,
            "t_done": self.t_done,
        }


@dataclass(slots=True)
class EpisodeRecord:
    """Everything one episode of the core produced; metrics are computed from it."""

    runtime: str
    t_start: float = 0.0
    t_end: float | None = None
    outcome: Outcome | None = None
    reason: str = ""
    rounds: list[RoundRecord] = field(default_factory=list)
    units: list[UnitRecord] = field(default_factory=list)
    t_wait: float = 0.0  # summed idle time: nothing executing
    t_wait_trailing: float = 0.0  # idle time at the end that no round's gap accounts for
    n_miss: int = 0
    n_halt: int = 0
    n_stale: int = 0  # replies for rounds no longer in flight, ignored
    n_disagree: int = 0  # late replies whose first steps differ from what already ran
    stop_issued: bool = False
