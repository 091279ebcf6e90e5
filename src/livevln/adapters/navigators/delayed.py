"""A navigator wrapper that takes the time a profile says the network and the model would take."""

from __future__ import annotations

import time

from livevln.ports.navigator import Navigator, NavReply, NavRequest, answers_concurrently
from livevln.ports.timing import TimingModel


class DelayedNavigator:
    """Answers like ``inner``, after sleeping the profile's inference latency (times
    ``time_scale``) minus the time ``inner`` itself took."""

    def __init__(self, inner: Navigator, timing: TimingModel, time_scale: float = 1.0) -> None:
        self.inner = inner
        self.timing = timing
        self.time_scale = time_scale

    @property
    def concurrent(self) -> bool:
        return answers_concurrently(self.inner)

    def reset(self) -> None:
        self.inner.reset()

    def infer(self, request: NavRequest) -> NavReply:
        started = time.monotonic()
        reply = self.inner.infer(request)
        latency = self.timing.inference_s(frames=request.observation.steps_since_last + 1,
                                          units=len(reply.units), t=request.observation.t)
        left = latency * self.time_scale - (time.monotonic() - started)
        if left > 0:
            time.sleep(left)
        return reply
