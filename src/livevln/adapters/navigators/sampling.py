"""The sampling parameters a chat navigator passes through to vLLM's OpenAI-compatible server.

``SAMPLING`` lists each one vLLM's chat-completions endpoint accepts that makes sense for a
navigator (one answer per request, plain text), with the range vLLM checks, so that a bad value
is refused here, in one line, before the robot moves, not by the server on every round.
``?temperature=0.2&top_p=0.9&seed=7&stop=stop`` in a ``navida+openai://`` URL sets them; ``stop``
may be given more than once. The first group is OpenAI's own; ``top_k``, ``min_p``,
``repetition_penalty`` and ``min_tokens`` are vLLM's extensions, which OpenAI's API refuses.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from livevln.core.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Sampling:
    """One parameter: how its text is read, and the values vLLM accepts."""

    kind: type  # float, int or str
    accepts: Callable[[Any], bool]
    means: str  # the accepted values, in words


SAMPLING: dict[str, Sampling] = {
    "temperature": Sampling(float, lambda v: 0 <= v <= 2, "0 to 2 (0: greedy, the default)"),
    "top_p": Sampling(float, lambda v: 0 < v <= 1, "above 0, at most 1"),
    "seed": Sampling(int, lambda v: True, "a whole number"),
    "stop": Sampling(str, lambda v: v != "", "a non-empty text; may be repeated"),
    "presence_penalty": Sampling(float, lambda v: -2 <= v <= 2, "-2 to 2"),
    "frequency_penalty": Sampling(float, lambda v: -2 <= v <= 2, "-2 to 2"),
    "top_k": Sampling(int, lambda v: v == -1 or v >= 0, "-1 or 0 (off), or at least 1"),
    "min_p": Sampling(float, lambda v: 0 <= v <= 1, "0 to 1"),
    "repetition_penalty": Sampling(float, lambda v: v > 0, "above 0 (1: none)"),
    "min_tokens": Sampling(int, lambda v: v >= 0, "0 or more, at most max_tokens"),
}
"""The sampling parameters passed through, as vLLM's request fields of the same names."""

REPEATABLE = ("stop",)


def sampling_params(query: Mapping[str, Sequence[str]], max_tokens: int
                    ) -> tuple[tuple[str, Any], ...]:
    """The sampling parameters of a URL's query (``parse_qs`` form; keys not in ``SAMPLING``
    are left to the caller), in the order of ``SAMPLING``; ``stop`` as a list. Raises
    ConfigError naming the parameter and the values it takes."""
    out: list[tuple[str, Any]] = []
    for name, spec in SAMPLING.items():
        texts = query.get(name)
        if not texts:
            continue
        if len(texts) > 1 and name not in REPEATABLE:
            raise ConfigError(f"--server: {name} given more than once in the query")
        values = [_value(name, spec, text) for text in texts]
        out.append((name, values if name in REPEATABLE else values[0]))
    chosen = dict(out)
    if chosen.get("min_tokens", 0) > max_tokens:
        raise ConfigError(f"--server: min_tokens ({chosen['min_tokens']}) is above max_tokens "
                          f"({max_tokens})")
    return tuple(out)


def _value(name: str, spec: Sampling, text: str) -> Any:
    value: Any
    try:
        value = spec.kind(text)
    except ValueError:
        value = None
    if isinstance(value, float) and not math.isfinite(value):
        value = None
    if value is None or not spec.accepts(value):
        shown = text if len(text) <= 40 else text[:40] + "..."
        raise ConfigError(f"--server: {name} must be {spec.means}, got {shown!r}")
    return value


def known_sampling() -> str:
    return ", ".join(SAMPLING)
