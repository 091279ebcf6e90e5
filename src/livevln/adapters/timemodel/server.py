"""A GPU server shared by a fleet, in virtual time: a queue, batched passes or steps, service time.

A request costs what a vision-language model spends on it: the vision encoder on each new frame
it carries (an assumption, the default: ``ENCODES``), the prefill of its prompt and image
tokens, and the decode of its units' tokens.
Encoding and prefill are compute-bound, so a batch costs the sum of its requests'; decode is
bound by reading the weights once per step, so a batch decodes its longest answer at a step
time that grows only by ``decode_batch_share`` per extra sequence. That is where batching pays.

Two servers run a ``ServerModel`` (``BATCHING``): whole passes, or vLLM's steps. Which waiting
requests go first is the ``policy`` (``POLICIES``). ``queue_s`` of a request is what the server
reports of the others' cost to it (``QUEUE_REPORTS``).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any

from livevln.core.errors import ProfileError
from livevln.ports.timing import ServerJob

HISTORIES = ("since_last", "window")
"""Which frames a prompt holds: ``since_last``, those since the sender's previous request (a
streaming navigator that keeps the rest in its KV cache); ``window``, the current frame and up
to ``max_frames - 1`` past ones spread over the whole episode (NaVIDA: a fresh single-turn
prompt per call), of which only the new ones go through the encoder (the rest are cached, an
assumption: ``ENCODES``)."""


ENCODES = ("new_frames", "every_image")
"""Which of a prompt's images go through the vision encoder. ``new_frames`` (the default) is an
assumption: only the frames new since the sender's previous request (at least the current one),
the rest served from an encoder cache. vLLM's cache of encoder outputs, and whether it serves
them across requests, differs by version; a server without one re-encodes the whole prompt:
``every_image``, every image of the window on every request (docs/fleets.md gives what it
changes)."""


BATCHING = ("static", "continuous")
"""``static``: whole passes over a batch, a request arriving meanwhile waits for the pass to
end (a server that batches, or one request at a time with ``max_batch = 1``);
``continuous``: iteration-level steps that requests join and leave (vLLM, SGLang)."""

POLICIES = ("fcfs", "deadline")
"""Which waiting requests a pass takes: ``fcfs``, the first to arrive; ``deadline``, those whose
senders need them soonest (``ServerJob.deadline``: a robot standing still first, a refresh
last), ties by arrival, as a server with priority scheduling does (vLLM's
``--scheduling-policy priority``)."""


QUEUE_REPORTS = ("admission", "shared")
"""What a reply's ``queue_s`` says: ``admission``, its wait before its first pass, or before the
first step that takes its prompt tokens (within the step's token budget, as vLLM schedules):
what vLLM reports (``metrics.queue_time_ms``, ``--enable-per-request-metrics``) and ``livevln
serve`` too; ``shared``, what the other requests cost it (on a continuous server, its time
beyond its time alone), which no server we know reports: the most a load-aware runtime could
learn. On a static server the two agree. A continuous server also reports each reply's mean
time between decoded tokens (``itl_s``, vLLM's ``mean_itl_ms``)."""


@dataclass(frozen=True, slots=True)
class ServerModel:
    """``[server]`` of a profile (docs/profiles.md)."""

    max_batch: int = 8
    batch_window_s: float = 0.0
    pass_s: float = 0.01  # fixed cost of one forward pass (scheduling, launches)
    encode_per_frame_s: float = 0.0  # vision encoder, per frame
    prompt_tokens: int = 0  # instruction and template, prefilled on every request
    tokens_per_frame: int = 0  # image tokens per frame
    prefill_per_token_s: float = 0.0
    tokens_per_unit: int = 0  # decoded tokens per unit of the answer (one more ends it)
    decode_per_token_s: float = 0.0  # one decode step of one sequence
    decode_batch_share: float = 0.0  # each extra sequence in a pass slows a step by this share
    spread: float = 0.0  # lognormal sigma of a request's time (of a pass, static)
    max_frames: int = 9  # images in a request's prompt at most
    history: str = "since_last"  # which frames a prompt holds (HISTORIES)
    policy: str = "fcfs"  # which waiting requests a pass takes (POLICIES)
    batching: str = "static"  # whole passes, or vLLM's steps (BATCHING)
    step_tokens: int = 2048  # continuous: prompt tokens prefilled per step at most
    queue_report: str = "admission"  # what a reply's queue_s says (QUEUE_REPORTS)
    encode: str = "new_frames"  # which images the encoder runs on (ENCODES): an assumption

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ProfileError(f"server.max_batch must be >= 1, got {self.max_batch}")
        if self.max_frames < 1:
            raise ProfileError(f"server.max_frames must be >= 1, got {self.max_frames}")
        if self.policy not in POLICIES:
            raise ProfileError(f"server.policy must be one of {', '.join(POLICIES)}, "
                               f"got {self.policy!r}")
        if self.batching not in BATCHING:
            raise ProfileError(f"server.batching must be one of {', '.join(BATCHING)}, "
                               f"got {self.batching!r}")
        if self.step_tokens < 1:
            raise ProfileError(f"server.step_tokens must be >= 1, got {self.step_tokens}")
        if self.queue_report not in QUEUE_REPORTS:
            raise ProfileError(f"server.queue_report must be one of {', '.join(QUEUE_REPORTS)}, "
                               f"got {self.queue_report!r}")
        if self.encode not in ENCODES:
            raise ProfileError(f"server.encode must be one of {', '.join(ENCODES)}, "
                               f"got {self.encode!r}")
        if self.history not in HISTORIES:
            raise ProfileError(f"server.history must be one of {', '.join(HISTORIES)}, "
                               f"got {self.history!r}")

    def images(self, frames: int, steps: int) -> int:
        """The images in the prompt of a request with ``frames`` new frames, after ``steps``
        steps of its episode."""
        if self.history == "window":
            return max(1, min(self.max_frames, steps + 1))
        return max(1, min(frames, self.max_frames))

    def prompt_size(self, images: int) -> int:
        """Prompt tokens of a request whose prompt holds ``images`` images."""
        return self.prompt_tokens + self.tokens_per_frame * images

    def encode_s(self, frames: int, images: int) -> float:
        """The vision encoder on the new frames (at least the current one, at most the
        prompt's images), or on every image of the prompt (``encode = "every_image"``)."""
        if self.encode == "every_image":
            return self.encode_per_frame_s * max(1, images)
        return self.encode_per_frame_s * max(1, min(frames, images))

    def request_s(self, frames: int, images: int) -> float:
        """Encode (``encode_s``) and prefill of a prompt of ``images`` images carrying
        ``frames`` new frames (compute-bound: a batch adds them up)."""
        return self.encode_s(frames, images) + self.prefill_per_token_s * self.prompt_size(images)

    def answer_tokens(self, units: int) -> int:
        """The tokens decoded for an answer of ``units`` units: theirs, and one that ends it."""
        return self.tokens_per_unit * units + 1

    def decode_s(self, units: list[int]) -> float:
        """Decode of a batch whose answers have ``units`` units each."""
        if not units:
            return 0.0
        steps = self.answer_tokens(max(units))
        return steps * self.decode_per_token_s * (1.0 + self.decode_batch_share
                                                  * (len(units) - 1))

    def pass_time(self, jobs: list[tuple[int, int, int]]) -> float:
        """One pass over ``jobs`` of (new frames, images, units), all prefilled then decoded
        together (before its jitter)."""
        total = self.pass_s + sum(self.request_s(f, i) for f, i, _ in jobs)
        return total + self.decode_s([u for _, _, u in jobs])

    def alone_s(self, frames: int, images: int, units: int) -> float:
        """The model time of a request with the server to itself (before its jitter): a pass
        of one (static), or its prefill steps and then one decode step per token
        (continuous)."""
        if self.batching == "static":
            return self.pass_time([(frames, images, units)])
        tokens = self.prompt_size(images)
        steps = max(1, math.ceil(tokens / self.step_tokens))
        decode = self.answer_tokens(units)
        return (steps * self.pass_s + self.prefill_per_token_s * tokens
                + self.encode_s(frames, images) + decode * (self.pass_s + self.decode_per_token_s))

    def jitter(self, rng: random.Random) -> float:
        """A request's (a static pass's) factor on its time: exp(N(0, spread)), drawn only
        when ``spread`` > 0."""
        return math.exp(rng.gauss(0.0, self.spread)) if self.spread > 0 else 1.0

    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


class _Server:
    """What both kinds of server share: the waiting requests in policy order, the clock of
    the running pass or step and of an idle server's next one, and the seconds computed."""

    def __init__(self, model: ServerModel, seed: int = 0) -> None:
        self.model = model
        self._rng = random.Random(seed)
        self._waiting: list[ServerJob] = []
        self._busy: list[tuple[float, float]] = []  # (start, end) of every pass or step
        self._t_end: float | None = None  # the running pass's or step's end
        self._t_wake: float | None = None  # an idle server's next start, once it has a job
        self._streamed: list[ServerJob] = []

    def next_time(self) -> float | None:
        return self._t_end if self._t_end is not None else self._t_wake

    def _wake_by(self, t: float) -> None:
        """An idle server starts at ``t`` at the latest."""
        self._t_wake = t if self._t_wake is None else min(self._t_wake, t)

    def images(self, frames: int, steps: int) -> int:
        return self.model.images(frames, steps)

    def take_streamed(self) -> list[ServerJob]:
        out, self._streamed = self._streamed, []
        return out

    def busy_s(self, t: float) -> float:
        """Seconds the server computed within [0, t]."""
        return sum(max(0.0, min(end, t) - start) for start, end in self._busy)

    def _take(self, n: int) -> list[ServerJob]:
        """The first ``n`` waiting requests by the policy."""
        if self.model.policy == "deadline":
            self._waiting.sort(key=lambda j: (j.deadline, j.t_arrive))
        taken, self._waiting = self._waiting[:n], self._waiting[n:]
        return taken


class StaticServer(_Server):
    """Whole passes (the SharedServer port): an idle server that receives a request waits up
    to ``batch_window_s`` for company (or until ``max_batch`` wait), then runs one pass over
    the first ``max_batch``; a request that arrives during a pass waits for its end. Its
    replies come whole, at the pass's end (it streams nothing)."""

    def __init__(self, model: ServerModel, seed: int = 0) -> None:
        super().__init__(model, seed)
        self._running: list[ServerJob] = []

    def arrive(self, job: ServerJob) -> None:
        self._waiting.append(job)
        if self._t_end is None:
            full = len(self._waiting) >= self.model.max_batch
            self._wake_by(job.t_arrive if full else job.t_arrive + self.model.batch_window_s)

    def advance(self, t: float) -> list[ServerJob]:
        done: list[ServerJob] = []
        if self._t_end is not None and t >= self._t_end:
            done, self._running, self._t_end = self._running, [], None
            self._t_wake = t if self._waiting else None
        if self._t_end is None and self._t_wake is not None and t >= self._t_wake:
            batch = self._take(self.model.max_batch)
            duration = self.model.pass_time([(j.frames, j.images, j.units) for j in batch])
            duration *= self.model.jitter(self._rng)
            for job in batch:
                job.t_start, job.t_end, job.batch = t, t + duration, len(batch)
                job.queue_s = t - job.t_arrive  # waiting for its pass
            self._running, self._t_wake, self._t_end = batch, None, t + duration
            self._busy.append((t, t + duration))
        return done


@dataclass(slots=True)
class _Sequence:
    job: ServerJob
    prefill: int  # prompt and image tokens still to prefill
    decode: int  # tokens still to decode
    jitter: float  # its factor on what it costs a step (``ServerModel.jitter``)
    encoded: bool = False
    t_first: float | None = None  # when its first token was decoded


class ContinuousServer(_Server):
    """Iteration-level batching, as vLLM schedules (the SharedServer port): the server runs
    steps back to back while it has work. Each step admits waiting requests up to
    ``max_batch`` running ones, prefills up to ``step_tokens`` of the admitted ones' prompts
    (a long prompt spans steps; a request's encoding, ``encode_s``, is done in its first; a request
    starts, ``t_start``, at its first step with prompt tokens), and decodes one token of
    every sequence whose prompt is done. A step costs ``pass_s``, its prefill
    and encoding, and one decode step (``decode_batch_share`` more per extra sequence). Each
    request draws one jitter factor when admitted: it scales its prefill and encoding, and
    its share of the step's fixed and decode cost, so a request alone takes ``alone_s`` times
    its factor, as it does for a robot alone (``simulate``). It streams: a step that completes
    a unit's tokens of an unfinished request reports it (``take_streamed``)."""

    def __init__(self, model: ServerModel, seed: int = 0) -> None:
        super().__init__(model, seed)
        self._running: list[_Sequence] = []
        self._plan: list[tuple[_Sequence, int]] = []  # this step's prefill chunks
        self._decoding: list[_Sequence] = []  # this step's decoders

    def arrive(self, job: ServerJob) -> None:
        self._waiting.append(job)
        if self._t_end is None:
            self._wake_by(job.t_arrive + self.model.batch_window_s)

    def advance(self, t: float) -> list[ServerJob]:
        done: list[ServerJob] = []
        if self._t_end is not None and t >= self._t_end:
            done = self._finish_step(t)
        if self._t_end is None and (self._running or self._waiting) and (
                self._t_wake is None or t >= self._t_wake):
            self._t_wake = None
            self._start_step(t)
        return done

    def _start_step(self, t: float) -> None:
        m = self.model
        room = m.max_batch - len(self._running)
        for job in self._take(max(0, room)):
            self._running.append(_Sequence(job, m.prompt_size(job.images),
                                           m.answer_tokens(job.units),
                                           m.jitter(self._rng)))
        for seq in self._running:
            seq.job.batch = max(seq.job.batch, len(self._running))
        budget = m.step_tokens
        self._plan = []
        own = 0.0  # what the step's prefill and encoding cost, each at its request's factor
        order = self._running
        if m.policy == "deadline":
            order = sorted(order, key=lambda q: (q.job.deadline, q.job.t_arrive))
        for seq in order:
            if seq.prefill > 0 and budget > 0:
                if seq.job.t_start is None:  # scheduled: its first tokens go through a step
                    seq.job.t_start = t
                chunk = min(seq.prefill, budget)
                budget -= chunk
                self._plan.append((seq, chunk))
                cost = m.prefill_per_token_s * chunk
                if not seq.encoded:
                    cost += m.encode_s(seq.job.frames, seq.job.images)
                    seq.encoded = True
                own += cost * seq.jitter
        self._decoding = [q for q in self._running if q.prefill == 0 and q.decode > 0]
        for seq in self._decoding:
            if seq.job.t_start is None:  # a request with no prompt tokens to prefill
                seq.job.t_start = t
        shared = m.pass_s
        if self._decoding:
            shared += m.decode_per_token_s * (1.0 + m.decode_batch_share
                                              * (len(self._decoding) - 1))
        in_step = {id(q): q for q, _ in self._plan} | {id(q): q for q in self._decoding}
        factor = sum(q.jitter for q in in_step.values()) / len(in_step) if in_step else 1.0
        duration = own + shared * factor
        self._t_end = t + duration
        self._busy.append((t, t + duration))

    def _finish_step(self, t: float) -> list[ServerJob]:
        for seq, chunk in self._plan:
            seq.prefill -= chunk
        per_unit = self.model.tokens_per_unit
        for seq in self._decoding:
            seq.decode -= 1
            if seq.t_first is None:
                seq.t_first = t
            job = seq.job
            decoded = self.model.answer_tokens(job.units) - seq.decode
            units = decoded // per_unit if per_unit > 0 else 0
            if seq.decode > 0 and units > job.streamed:  # the finished reply comes at its end
                job.streamed = units
                self._streamed.append(job)
        finished = [q for q in self._running if q.prefill == 0 and q.decode == 0]
        self._running = [q for q in self._running if q.decode > 0]
        self._t_end = None
        for seq in finished:
            job = seq.job
            job.t_end = t
            tokens = self.model.answer_tokens(job.units)
            if seq.t_first is not None and tokens > 1:  # vLLM's mean_itl_ms
                job.itl_s = (t - seq.t_first) / (tokens - 1)
            if self.model.queue_report == "admission":
                assert job.t_start is not None  # it went through steps
                job.queue_s = job.t_start - job.t_arrive
                continue
            # Sharing steps with others, not only waiting for admission, is what they cost it.
            alone = self.model.alone_s(job.frames, job.images, job.units) * seq.jitter
            job.queue_s = max(0.0, (t - job.t_arrive) - alone)
        return [q.job for q in finished]


def make_server(model: ServerModel, seed: int = 0) -> StaticServer | ContinuousServer:
    """The server ``model.batching`` says."""
    if model.batching == "continuous":
        return ContinuousServer(model, seed)
    return StaticServer(model, seed)
