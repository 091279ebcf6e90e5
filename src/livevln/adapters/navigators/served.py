"""Navigators that ``livevln serve`` can host, each built per session from the episode's reset.

The null navigator and a Qwen2.5-VL checkpoint are here; the embedded world's oracle needs the
world and evaluation's world cache, so ``livevln.eval.served`` registers it (``register``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any

from livevln.adapters.timemodel.profile import Profile
from livevln.adapters.transport.protocol import Infer, Reset
from livevln.core.errors import ConfigError
from livevln.core.variants import PRESETS, NavigatorPreset
from livevln.ports.navigator import Navigator, NavReply, NavRequest


class NullNavigator:
    """Decodes the frame as a model's preprocessing would, then answers ``horizon`` forward
    steps at once: for measuring what the runtime and the transport cost beyond the model."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.frames_decoded = 0

    def reset(self) -> None:
        pass

    def infer(self, request: NavRequest) -> NavReply:
        from livevln.adapters.transport.codec import jpeg_decode
        from livevln.core.units import FORWARD

        jpeg = request.observation.frame.get("rgb_jpeg")
        if isinstance(jpeg, bytes):
            jpeg_decode(jpeg)
            self.frames_decoded += 1
        return NavReply(request.round, (FORWARD,) * self.horizon)


def null_factory(preset: NavigatorPreset, options: dict[str, Any]
                 ) -> Callable[[Reset], Navigator]:
    return lambda reset: NullNavigator(preset.horizon)


def qwen_factory(preset: NavigatorPreset, options: dict[str, Any]
                 ) -> Callable[[Reset], Navigator]:
    """A Qwen2.5-VL checkpoint (``options["model"]``), one navigator state per session; the
    weights are loaded once and shared by the sessions."""
    from livevln.adapters.navigators.hf_qwen import QwenVLConfig, QwenVLNavigator

    if not options.get("model"):
        raise ConfigError("--navigator hf-qwen-vl needs --model PATH (a save_pretrained folder)")
    config = QwenVLConfig(model=str(options["model"]), grammar=preset.name,
                          max_new_tokens=int(options.get("max_new_tokens", 32)))
    shared = QwenVLNavigator(config)  # load now: fail at start, not at the first episode
    lock = threading.Lock()
    batcher = _QwenBatch(shared, lock)

    def build(reset: Reset) -> Navigator:
        return _SessionQwen(batcher)

    return build


class _QwenBatch:
    """The batch entry point of the shared model: one generate over requests of several
    sessions, each with its own frame history."""

    def __init__(self, shared: Any, lock: threading.Lock) -> None:
        self.shared = shared
        self.lock = lock

    def infer_batch(self, items: Sequence[tuple[Navigator, NavRequest]]
                    ) -> list[NavReply | Exception]:
        histories = [getattr(navigator, "history", None) for navigator, _ in items]
        if any(not isinstance(h, list) for h in histories):
            raise TypeError("the Qwen batch takes only its own sessions' navigators")
        with self.lock:
            return self.shared.infer_batch(  # type: ignore[no-any-return]
                [request for _, request in items], histories)


class _SessionQwen:
    """A session's view of the shared model: its own frame history, one generate at a time;
    ``batcher`` is the entry point through which the server batches several sessions."""

    supports_prefix = True

    def __init__(self, batcher: _QwenBatch) -> None:
        self.batcher = batcher
        self.history: list[Any] = []

    def reset(self) -> None:
        self.history = []

    def infer(self, request: NavRequest) -> NavReply:
        (result,) = self.batcher.infer_batch([(self, request)])
        if isinstance(result, Exception):
            raise result
        return result


ServedFactory = Callable[[NavigatorPreset, dict[str, Any]], Callable[[Reset], Navigator]]
"""What ``serve`` builds a navigator from: (preset, options) -> a per-session factory."""

SERVED: dict[str, ServedFactory] = {
    "null": null_factory,
    "hf-qwen-vl": qwen_factory,
}

# What each servable navigator needs in a frame (stated in the handshake).
INPUTS: dict[str, tuple[str, ...]] = {"null": ("rgb",), "hf-qwen-vl": ("rgb",)}


def register(name: str, factory: ServedFactory, inputs: tuple[str, ...], *,
             first: bool = False) -> None:
    """Make ``name`` servable from a layer above the adapters, which import nothing above
    them: the embedded world's oracle is registered by ``livevln.eval.served``. ``first``
    lists it before the others (where ``serve`` names what it can host)."""
    entries = {name: factory, **SERVED} if first else {**SERVED, name: factory}
    SERVED.clear()
    SERVED.update(entries)
    INPUTS[name] = inputs

# The servable navigators whose sessions share a batch entry point (serve --max-batch).
BATCHED = ("hf-qwen-vl",)


def build_factory(name: str, preset_name: str, options: dict[str, Any] | None = None
                  ) -> tuple[NavigatorPreset, Callable[[Reset], Navigator]]:
    if name not in SERVED:
        raise ConfigError(f"unknown navigator {name!r}; servable: {', '.join(SERVED)}")
    preset = PRESETS[preset_name]
    return preset, SERVED[name](preset, options or {})


def profile_delay(profile: Profile, time_scale: float) -> Callable[[Reset], Callable[[Infer, int],
                                                                               float]]:
    """``serve --profile``: per episode, the simulated model time of each request, in wall
    seconds. A request's prompt history is the episode's steps so far, as in virtual time."""

    def delay(reset: Reset) -> Callable[[Infer, int], float]:
        timing = profile.for_episode(reset.seed, reset.index)
        steps = 0  # the episode's steps run before each request

        def seconds(message: Infer, n_units: int) -> float:
            nonlocal steps
            steps += message.steps_since_last
            return time_scale * timing.inference_s(
                frames=message.steps_since_last + 1, units=n_units, t=message.t, steps=steps)

        return seconds

    return delay
