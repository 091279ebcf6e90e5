"""Fleets: the shared-server model (passes, steps, policies), the fleet driver, the capacity
curves and `livevln fleet`, and the load-aware runtime's economy in the core."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from livevln.adapters.timemodel import ProfileError, load_profile, parse_profile
from livevln.adapters.timemodel.server import (
    ContinuousServer,
    ServerModel,
    StaticServer,
    make_server,
)
from livevln.cli.main import main
from livevln.core import (
    Execute,
    Halt,
    Phase,
    ReplyReceived,
    ReplyStreamed,
    RequestSent,
    Runtime,
    Sense,
    Start,
    UnitDone,
    make_config,
)
from livevln.core.config import DurationPrior
from livevln.core.errors import ConfigError
from livevln.core.events import Outcome, Role
from livevln.core.units import FORWARD, LEFT, RIGHT
from livevln.core.variants import PRESETS
from livevln.drivers.fleet import FleetDriver
from livevln.drivers.replies import reply_event
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.fleet import (
    FleetConfig,
    capacity,
    fleet_json,
    fleet_point,
    run_fleet,
    server_model,
)
from livevln.eval.routes import generate_route
from livevln.eval.runner import episode_driver
from livevln.ports.navigator import NavReply
from livevln.ports.timing import ServerJob

# A pass: 0.1 s, 0.05 s per new frame, 0.001 s per prompt token (10 + 20 per image), decode
# 0.01 s a step (2 tokens a unit and an end token), +50% a step per extra sequence.
MODEL = ServerModel(max_batch=4, pass_s=0.1, encode_per_frame_s=0.05, prompt_tokens=10,
                    tokens_per_frame=20, prefill_per_token_s=0.001, tokens_per_unit=2,
                    decode_per_token_s=0.01, decode_batch_share=0.5, max_frames=9)


def _job(i: int, t: float, frames: int = 1, images: int = 1, units: int = 1,
         deadline: float = math.inf) -> ServerJob:
    return ServerJob(i, frames, images, units, t, deadline)


def _drain(server: StaticServer | ContinuousServer, jobs: list[ServerJob]) -> list[ServerJob]:
    """Feed ``jobs`` at their arrival times and run the server until all are done."""
    pending = sorted(jobs, key=lambda j: j.t_arrive)
    done: list[ServerJob] = []
    while len(done) < len(jobs):
        t_next = server.next_time()
        if pending and (t_next is None or pending[0].t_arrive <= t_next):
            server.arrive(pending.pop(0))
            continue
        assert t_next is not None
        done += server.advance(t_next)
    return done


# ---- the server model ---------------------------------------------------------------------


def test_a_pass_costs_encode_and_prefill_of_each_request_and_one_shared_decode() -> None:
    # frames 2 of 3 images, units 2: encode 0.1, prefill (10 + 60) * 0.001 = 0.07
    assert MODEL.request_s(2, 3) == pytest.approx(0.17)
    # decode: 2 * 2 + 1 = 5 steps of 0.01 s, 3 sequences: x (1 + 0.5 * 2)
    assert MODEL.decode_s([2, 1, 2]) == pytest.approx(0.1)
    assert MODEL.pass_time([(2, 3, 2), (1, 1, 1)]) == pytest.approx(
        0.1 + 0.17 + (0.05 + 0.03) + 5 * 0.01 * 1.5)


def test_the_window_history_holds_up_to_max_frames_spread_over_the_episode() -> None:
    window = ServerModel(max_frames=9, history="window")
    assert [window.images(1, steps) for steps in (0, 3, 8, 40)] == [1, 4, 9, 9]
    assert [MODEL.images(frames, 40) for frames in (1, 4, 20)] == [1, 4, 9]  # since_last


def test_encoding_every_image_is_an_option_beside_the_new_frames_assumption() -> None:
    # The default (an assumption: an encoder cache): only the new frames are encoded.
    assert MODEL.encode == "new_frames"
    assert MODEL.encode_s(2, 3) == pytest.approx(2 * MODEL.encode_per_frame_s)
    every = dataclasses.replace(MODEL, encode="every_image")
    assert every.encode_s(2, 3) == pytest.approx(3 * MODEL.encode_per_frame_s)
    assert every.request_s(2, 3) - MODEL.request_s(2, 3) == pytest.approx(
        MODEL.encode_per_frame_s)
    assert every.alone_s(1, 9, 3) > MODEL.alone_s(1, 9, 3)
    stepped = dataclasses.replace(every, batching="continuous")
    a = _job(0, 0.0, 1, 3, 1)
    _drain(ContinuousServer(stepped), [a])
    assert a.t_end == pytest.approx(stepped.alone_s(1, 3, 1))
    with pytest.raises(ProfileError, match="encode"):
        ServerModel(encode="cached")
    data = tomllib.loads((resources.files("livevln.adapters.timemodel") / "profiles"
                          / "fleet-7b.toml").read_text(encoding="utf-8"))
    parsed = parse_profile({**data, "server": {**data["server"], "encode": "every_image"}})
    assert parsed.server is not None and parsed.server.encode == "every_image"
    profile = load_profile("fleet-7b")
    assert server_model(profile, FleetConfig(("blocking",))).encode == "new_frames"
    assert server_model(profile, FleetConfig(("blocking",), encode="every_image")).encode \
        == "every_image"


def test_a_static_server_batches_what_waits_and_a_late_request_waits_for_the_pass() -> None:
    server = StaticServer(MODEL)
    a, b, c = _job(0, 0.0), _job(1, 0.0), _job(2, 0.05)
    done = _drain(server, [a, b, c])
    one = MODEL.pass_time([(1, 1, 1)] * 2)
    assert (a.batch, b.batch, a.t_end) == (2, 2, pytest.approx(one))
    assert c.t_start == pytest.approx(one) and c.queue_s == pytest.approx(one - 0.05)
    assert c.t_end == pytest.approx(one + MODEL.pass_time([(1, 1, 1)]))
    assert [j.key for j in done] == [0, 1, 2]
    assert server.busy_s(c.t_end) == pytest.approx(c.t_end)


def test_a_batching_window_waits_for_company_until_the_batch_is_full() -> None:
    windowed = ServerModel(max_batch=2, batch_window_s=0.2, pass_s=0.1)
    a, b = _job(0, 0.0), _job(1, 0.05)
    _drain(StaticServer(windowed), [a, b])
    assert a.t_start == b.t_start == pytest.approx(0.05)  # full at b's arrival
    c = _job(2, 0.0)
    _drain(StaticServer(windowed), [c])
    assert c.t_start == pytest.approx(0.2)  # alone: the whole window


def test_the_deadline_policy_serves_the_most_urgent_first() -> None:
    one_at_a_time = ServerModel(max_batch=1, pass_s=0.1, policy="deadline")
    busy = _job(0, 0.0)
    lazy, urgent = _job(1, 0.01, deadline=9.0), _job(2, 0.02, deadline=1.0)
    _drain(StaticServer(one_at_a_time), [busy, lazy, urgent])
    assert urgent.t_start is not None and lazy.t_start is not None
    assert urgent.t_start < lazy.t_start
    lazy2, urgent2 = _job(1, 0.01, deadline=9.0), _job(2, 0.02, deadline=1.0)
    _drain(StaticServer(ServerModel(max_batch=1, pass_s=0.1)), [_job(0, 0.0), lazy2, urgent2])
    assert lazy2.t_start is not None and urgent2.t_start is not None
    assert lazy2.t_start < urgent2.t_start  # fcfs


def test_a_continuous_server_alone_takes_its_documented_time_and_shared_steps_cost_more() -> None:
    stepped = ServerModel(batching="continuous", max_batch=8, step_tokens=25, pass_s=0.002,
                          encode_per_frame_s=0.05, prompt_tokens=10, tokens_per_frame=20,
                          prefill_per_token_s=0.001, tokens_per_unit=2,
                          decode_per_token_s=0.01, decode_batch_share=0.1, max_frames=9,
                          queue_report="shared")
    alone = _job(0, 0.0, frames=1, images=2, units=3)  # 50 prompt tokens: 2 steps of 25
    _drain(ContinuousServer(stepped), [alone])
    assert alone.t_end == pytest.approx(stepped.alone_s(1, 2, 3))
    assert alone.t_end == pytest.approx(2 * 0.002 + 0.05 + 0.05 + 7 * (0.002 + 0.01))
    assert alone.queue_s == pytest.approx(0.0, abs=1e-12)
    assert alone.itl_s == pytest.approx(0.002 + 0.01)  # a decode step: 7 tokens, 6 gaps
    a, b = _job(0, 0.0, 1, 2, 3), _job(1, 0.0, 1, 2, 3)
    _drain(ContinuousServer(stepped), [a, b])
    assert a.t_end is not None and b.t_end is not None
    assert min(a.t_end, b.t_end) > alone.t_end  # they share the steps
    assert max(a.t_end, b.t_end) < 2 * alone.t_end  # decoding together is cheaper
    assert a.queue_s > 0 and b.queue_s > 0 and a.batch == b.batch == 2
    assert a.itl_s is not None and a.itl_s > alone.itl_s  # its tokens come slower


def test_a_continuous_server_reporting_admission_says_only_the_wait_for_its_first_step() -> None:
    """As vLLM's queue_time_ms: two requests admitted at once share every step and each costs
    the other, yet neither waited to be admitted; a third past max_batch did."""
    stepped = ServerModel(batching="continuous", max_batch=2, pass_s=0.002, prompt_tokens=10,
                          prefill_per_token_s=0.001, tokens_per_unit=2,
                          decode_per_token_s=0.01, decode_batch_share=0.1,
                          queue_report="admission")
    a, b, c = _job(0, 0.0), _job(1, 0.0), _job(2, 0.0)
    _drain(ContinuousServer(stepped), [a, b, c])
    assert a.queue_s == b.queue_s == 0.0
    assert a.t_start is not None and c.t_start is not None and a.t_end is not None
    assert c.queue_s == pytest.approx(c.t_start - c.t_arrive) and c.t_start >= a.t_end
    shared = dataclasses.replace(stepped, queue_report="shared")
    a2, b2 = _job(0, 0.0), _job(1, 0.0)
    _drain(ContinuousServer(shared), [a2, b2])
    assert a2.queue_s > 0 and b2.queue_s > 0  # the same steps, reported as what they cost
    # As vLLM schedules: a request begins when its first prompt tokens go through a step;
    # long prompts that fill the step's token budget make the later ones wait for it.
    chunked = dataclasses.replace(stepped, max_batch=8, step_tokens=25, tokens_per_frame=40)
    jobs = [_job(i, 0.0) for i in range(4)]  # 50 prompt tokens each: two steps apiece
    _drain(ContinuousServer(chunked), jobs)
    waits = [j.queue_s for j in jobs]
    assert waits[0] == 0.0 and waits == sorted(waits) and len(set(waits)) == 4
    with pytest.raises(ProfileError, match="queue_report"):
        ServerModel(queue_report="total")


def test_a_continuous_deadline_server_prefills_the_urgent_prompt_first() -> None:
    stepped = ServerModel(batching="continuous", max_batch=8, step_tokens=30, pass_s=0.001,
                          prompt_tokens=0, tokens_per_frame=30, prefill_per_token_s=0.001,
                          tokens_per_unit=1, decode_per_token_s=0.001, policy="deadline")
    lazy, urgent = _job(0, 0.0, 1, 3, 1, deadline=9.0), _job(1, 0.0, 1, 1, 1, deadline=1.0)
    _drain(ContinuousServer(stepped), [lazy, urgent])
    assert urgent.t_end is not None and lazy.t_end is not None and urgent.t_end < lazy.t_end


def test_a_continuous_server_streams_each_unit_once_its_tokens_are_decoded() -> None:
    stepped = ServerModel(batching="continuous", max_batch=8, pass_s=0.001, prompt_tokens=10,
                          prefill_per_token_s=0.001, tokens_per_unit=2,
                          decode_per_token_s=0.01)
    server = ContinuousServer(stepped)
    job = _job(0, 0.0, units=3)  # 7 tokens: units at the 2nd, 4th and 6th, the end at the 7th
    server.arrive(job)
    streamed: list[tuple[float, int]] = []
    while job.t_end is None:
        t = server.next_time()
        assert t is not None
        server.advance(t)
        streamed += [(t, j.streamed) for j in server.take_streamed()]
    assert [n for _, n in streamed] == [1, 2, 3]
    times = [t for t, _ in streamed]
    assert times == sorted(times) and times[-1] < job.t_end
    assert times[0] == pytest.approx(stepped.alone_s(1, 1, 3) - 5 * (0.001 + 0.01))
    static = StaticServer(MODEL)
    _drain(static, [_job(1, 0.0, units=3)])
    assert static.take_streamed() == []  # whole passes: the reply comes whole


def test_a_profile_gives_server_or_inference_not_both() -> None:
    data = tomllib.loads((resources.files("livevln.adapters.timemodel") / "profiles"
                          / "fleet-7b.toml").read_text(encoding="utf-8"))
    assert parse_profile(data).server is not None
    both = {**data, "inference": {"median_s": 0.2}}
    with pytest.raises(ProfileError, match=r"inference.*must not be given with \[server\]"):
        parse_profile(both)
    bad = {**data, "server": {**data["server"], "policy": "random"}}
    with pytest.raises(ProfileError, match="policy"):
        parse_profile(bad)


def test_a_robot_alone_on_fleet_3b_has_navida_g1s_model_time_at_its_median() -> None:
    fleet, paper = load_profile("fleet-3b").server, load_profile("navida-g1")
    assert fleet is not None
    # A native round: 4 new frames, 9 images in the prompt, 3 units.
    native = paper.inference.median_s + paper.per_frame_s * 4
    assert fleet.alone_s(4, 9, 3) == pytest.approx(native, rel=0.05)


# ---- the fleet ----------------------------------------------------------------------------


def _config(**kw: Any) -> FleetConfig:
    return FleetConfig(**{"runtimes": ("livevln",), "duration_s": 60.0, **kw})


def test_the_same_fleet_twice_is_the_same_fleet() -> None:
    profile = load_profile("fleet-3b")
    first = fleet_point(profile, "livevln-fleet", 3, _config())
    assert fleet_point(profile, "livevln-fleet", 3, _config()) == first


def test_one_robot_on_a_static_server_never_queues_and_more_robots_load_it() -> None:
    profile = load_profile("fleet-3b")
    points = [fleet_point(profile, "livevln", n, _config()) for n in (1, 2, 4)]
    assert points[0]["queue_s_p95"] == 0.0 and points[0]["batch_mean"] == 1.0
    utilisation = [p["utilisation"] for p in points]
    assert utilisation == sorted(utilisation) and utilisation[-1] > 0.95
    assert points[-1]["queue_s_p50"] > points[0]["queue_s_p50"]
    assert points[-1]["eta_wait"] > points[0]["eta_wait"]
    # Requests per second stop growing once the server is saturated.
    assert points[-1]["requests_per_s"] < 2 * points[1]["requests_per_s"]


def test_blocking_alone_on_fleet_3b_waits_like_the_papers_native_navida_row() -> None:
    point = fleet_point(load_profile("fleet-3b"), "blocking", 1, _config(duration_s=300.0))
    assert point["episodes"] >= 6
    assert point["eta_wait"] == pytest.approx(0.305, abs=0.02)  # the native row: 30.5%


def test_one_robot_keeps_the_server_busy_for_its_episodes_server_seconds() -> None:
    """One robot running episodes back to back: the server is busy for what each episode
    costs it, out of each episode's time."""
    point = fleet_point(load_profile("fleet-3b"), "livevln", 1, _config(duration_s=200.0))
    assert 0 < point["server_s_per_episode"] < point["t_episode"]
    assert point["utilisation"] == pytest.approx(
        point["server_s_per_episode"] / point["t_episode"], rel=0.1)


def test_a_reply_whose_episode_ended_is_dropped_and_the_next_episode_starts_clean() -> None:
    """A step limit ends the episode while a request is still at a slow server: its reply
    must not reach the robot's next episode."""
    profile = load_profile("fleet-3b")
    slow = dataclasses.replace(profile, server=dataclasses.replace(
        profile.server, pass_s=3.0))  # every reply comes long after the guard ends
    server = make_server(slow.server)
    preset = PRESETS[slow.navigator]
    episodes: list[int] = []
    fleet: FleetDriver

    def next_episode(r: int) -> VirtualDriver | None:
        if len(episodes) == 3:
            return None
        episodes.append(len(episodes))
        route = generate_route(0, len(episodes), preset, "short")
        driver, _, _ = episode_driver("livevln", slow, route, 0, route=fleet, step_limit=6)
        return driver

    stale = []
    original = FleetDriver._deliver

    def spy(self: FleetDriver, job: ServerJob, t: float) -> None:
        stale.append(self._robots.get(job.key.robot.index) is not job.key.robot)
        original(self, job, t)

    fleet = FleetDriver(server, next_episode, [0.0])
    FleetDriver._deliver = spy  # type: ignore[method-assign]
    try:
        run = fleet.run()
    finally:
        FleetDriver._deliver = original  # type: ignore[method-assign]
    assert any(stale)  # some replies came back to an ended episode ...
    assert [e.record.outcome for e in run.episodes] == [Outcome.STEP_LIMIT] * 3
    assert all(e.record.n_stale == 0 for e in run.episodes)  # ... but no next episode's


def test_a_refresh_that_rolls_over_is_needed_when_the_new_guard_runs_out() -> None:
    rt = Runtime(make_config("livevln-adaptive", "navida", ONE_S))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, LEFT, FORWARD)), 0.5)
    rt.poll(0.5)  # round 1 sensed at once (not confident yet)
    rt.handle(RequestSent(1), 0.5)
    rt.handle(ReplyReceived(1, (FORWARD, RIGHT, FORWARD)), 0.6)  # held, early
    (refresh,) = rt.poll(0.6)
    assert isinstance(refresh, Sense) and rt.need_by(refresh.round) == math.inf
    rt.handle(RequestSent(refresh.round), 0.6)
    rt.handle(UnitDone(0), 1.5)  # the handoff: the refresh is now the round it needs
    rt.poll(1.5)
    assert rt.in_flight == refresh.round
    assert rt.need_by(refresh.round) == pytest.approx(1.5 + len(rt.queue) + 1.0)


def test_the_economy_stops_refreshes() -> None:
    for queue_s, refreshes in ((0.0, True), (1.0, False)):
        rt = _fleet_runtime()
        rt.handle(Start(), 0.0)
        rt.poll(0.0)
        rt.handle(RequestSent(0), 0.0)
        rt.handle(ReplyReceived(0, (FORWARD, LEFT, FORWARD), queue_s=queue_s), 0.5)
        cmds = rt.poll(0.5)
        sense = next(c for c in cmds if isinstance(c, Sense))
        rt.handle(RequestSent(sense.round), 0.5)
        rt.handle(ReplyReceived(sense.round, (FORWARD, RIGHT, FORWARD), queue_s=queue_s), 0.6)
        sent = [c for c in rt.poll(0.6) if isinstance(c, Sense)]
        assert bool(sent) is refreshes


def test_capacity_is_the_last_size_before_the_limit_is_first_passed() -> None:
    curve = [{"robots": n, "eta_wait": e} for n, e in ((1, 0.01), (2, 0.04), (4, 0.06),
                                                        (8, 0.03))]
    assert capacity(curve, 0.05) == 2
    assert capacity(curve, 0.005) == 0
    assert capacity(curve, 0.5) == 8


def test_the_capacity_is_exact_to_one_robot_and_a_mean_over_the_seeds() -> None:
    profile = load_profile("fleet-3b")
    config = _config(runtimes=("livevln",), robots=(1, 2, 8), seeds=2, duration_s=60.0)
    entry = run_fleet(profile, config)["runtimes"]["livevln"]
    sizes = [p["robots"] for p in entry["curve"]]
    best = entry["capacity"]
    assert 2 <= best < 8 and sizes[:2] == [1, 2] and sizes[-1] == 8
    # Every size from the capacity up to the first one over the limit was run, none past it.
    assert sizes[2:-1] == list(range(3, sizes[-2] + 1)) and sizes[-2] == best + 1
    assert entry["curve"][-2]["eta_wait"] > config.eta_limit
    two = next(p for p in entry["curve"] if p["robots"] == 2)
    alone = [fleet_point(profile, "livevln", 2, dataclasses.replace(config, seed=s))
             for s in (0, 1)]
    assert two["eta_wait_by_seed"] == [p["eta_wait"] for p in alone]
    assert two["eta_wait"] == pytest.approx(sum(two["eta_wait_by_seed"]) / 2)
    assert two["episodes"] == sum(p["episodes"] for p in alone)
    assert entry["capacity_every_seed"] <= best
    unrefined = run_fleet(profile, dataclasses.replace(config, refine=False))
    assert [p["robots"] for p in unrefined["runtimes"]["livevln"]["curve"]] == [1, 2, 8]


def test_refinement_also_runs_below_the_first_size_and_for_every_seed() -> None:
    """A grid whose first size is already over the limit is refined from one robot up; the
    capacity on every seed is exact too; a point without episodes is null in the JSON."""
    profile = load_profile("fleet-3b")
    entry = run_fleet(profile, _config(robots=(4, 8), seeds=2, duration_s=60.0)
                      )["runtimes"]["livevln"]
    sizes = [p["robots"] for p in entry["curve"]]
    assert sizes[0] == 1 and sizes[-2:] == [4, 8] and 1 <= entry["capacity"] <= 3
    assert sizes == sorted(set(sizes))
    every = entry["capacity_every_seed"]
    assert every + 1 in sizes  # the size that first fails on some seed was run
    empty = run_fleet(profile, _config(robots=(1,), duration_s=2.5, refine=False))
    text = fleet_json([empty])
    doc = json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in the JSON"))
    assert doc["runtimes"]["livevln"]["curve"][0]["eta_wait"] is None


def test_a_fleet_needs_a_server_profile() -> None:
    with pytest.raises(Exception, match="no \\[server\\] table"):
        run_fleet(load_profile("navida-g1"), _config())


def test_the_fleet_command_writes_the_documented_json_and_report(tmp_path: Path) -> None:
    out = tmp_path / "fleet.json"
    assert main(["fleet", "--profile", "fleet-3b", "--runtimes", "livevln,livevln-fleet",
                 "--robots", "1,2", "--duration", "40", "--json", str(out),
                 "--report", str(tmp_path / "report"), "--format", "json"]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["profile"]["name"] == "fleet-3b"
    assert set(doc["runtimes"]) == {"livevln", "livevln-fleet"}
    for entry in doc["runtimes"].values():
        assert isinstance(entry["capacity"], int)
        assert [p["robots"] for p in entry["curve"]] == [1, 2]
        for key in ("eta_wait", "t_wait_after_boot", "n_miss", "requests_per_s", "utilisation",
                    "server_s_per_episode"):
            assert all(isinstance(p[key], float) for p in entry["curve"])
    report = tmp_path / "report"
    assert (report / "img" / "capacity-fleet-3b.png").stat().st_size > 0
    assert json.loads((report / "fleet.json").read_text()) == doc
    assert "robots per server" in (report / "tables.md").read_text()


def test_the_fleet_command_refuses_a_profile_without_a_server(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fleet", "--profile", "navida-g1", "--robots", "1", "--duration", "5"]) == 2
    assert "no [server] table" in capsys.readouterr().err


# ---- the core: what the server reports, and the economy ------------------------------------

ONE_S = DurationPrior(forward_per_step_s=1.0, turn_per_step_s=1.0, alpha=0.0)


def test_a_servers_queue_report_reaches_the_core_only_when_it_is_a_number() -> None:
    def queue(timing: dict[str, Any]) -> float | None:
        event = reply_event(NavReply(0, (FORWARD,), timing=timing))
        assert isinstance(event, ReplyReceived)
        return event.queue_s

    assert queue({"queue_s": 0.25}) == 0.25
    assert [queue(t) for t in ({}, {"queue_s": "x"}, {"queue_s": -1.0},
                               {"queue_s": float("nan")}, {"queue_s": True})] == [None] * 5


def _fleet_runtime() -> Runtime:
    return Runtime(make_config("livevln-fleet", "navida", ONE_S))


def test_need_by_is_now_for_a_robot_standing_still_and_the_end_of_its_units_under_a_guard(
        ) -> None:
    rt = _fleet_runtime()
    rt.handle(Start(), 0.0)
    assert rt.poll(0.0) == [Sense(0, (), 0.0)]
    assert rt.need_by(0) == 0.0
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, LEFT, FORWARD)), 0.5)
    cmds = rt.poll(0.5)
    assert cmds[0] == Execute(0, FORWARD, 0, Role.GUARD)
    sense = next(c for c in cmds if isinstance(c, Sense))
    assert rt.need_by(sense.round) == pytest.approx(1.5)  # the guard's 1 s unit ends at 1.5


def _streamed_bootstrap(name: str) -> Runtime:
    rt = Runtime(make_config(name, "navida", ONE_S))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyStreamed(0, (FORWARD,)), 0.3)
    return rt


def test_a_waiting_robot_starts_on_the_streamed_first_unit_and_the_reply_continues_it() -> None:
    rt = _streamed_bootstrap("livevln-fleet")
    assert rt.poll(0.3) == [Execute(0, FORWARD, 0, Role.GUARD)]
    rt.handle(ReplyReceived(0, (FORWARD, LEFT, RIGHT)), 0.6)
    rt.poll(0.6)
    first = rt.record.rounds[0]
    assert first.dropped_steps == 1 and first.agreed is True and first.t_issue == 0.3
    rt.handle(UnitDone(0), 1.3)
    assert Execute(1, LEFT, 0, Role.GUARD) in rt.poll(1.3)
    assert rt.record.t_wait == pytest.approx(0.3) and rt.record.n_miss == 0
    # The paper's runtime takes whole replies: it waits for the reply.
    paper = _streamed_bootstrap("livevln")
    assert paper.poll(0.3) == [] and paper.executing is None


def test_streamed_units_run_only_where_they_agree_with_what_the_robot_did() -> None:
    rt = _streamed_bootstrap("livevln-fleet")
    rt.handle(UnitDone(0), 1.3)  # the reply is not there: a miss, and the robot waits
    assert isinstance(rt.poll(1.3)[-1], Halt) and rt.record.n_miss == 1
    rt.handle(ReplyStreamed(0, (FORWARD, LEFT)), 1.4)  # the next streamed unit: at once
    assert rt.poll(1.4) == [Execute(1, LEFT, 0, Role.GUARD)]
    rt.handle(UnitDone(1), 2.4)  # no streamed unit left: a second miss, waiting again
    rt.poll(2.4)
    # A stream whose steps differ from those the robot ran is not run.
    rt.handle(ReplyStreamed(0, (LEFT, LEFT, RIGHT)), 2.5)
    assert rt.poll(2.5) == [] and rt.executing is None
    assert rt.record.n_miss == 2


def test_a_streamed_unit_supersedes_the_old_tail_no_backup_runs_from_it() -> None:
    rt = _fleet_runtime()
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD,) * 6), 0.5)  # a guard of one, a tail of five
    rt.poll(0.5)
    rt.handle(RequestSent(1), 0.5)
    rt.handle(ReplyStreamed(1, (LEFT,)), 1.4)
    rt.handle(UnitDone(0), 1.5)  # the guard ran out: the streamed unit, not the old tail
    assert rt.poll(1.5) == [Execute(1, LEFT, 1, Role.GUARD)] and rt.tail == ()
    rt.handle(UnitDone(1), 2.5)  # nothing more streamed: wait, rather than back up
    assert isinstance(rt.poll(2.5)[-1], Halt)
    rt.handle(ReplyReceived(1, (LEFT, RIGHT, RIGHT)), 2.8)
    assert Execute(2, RIGHT, 1, Role.GUARD) in rt.poll(2.8)
    assert rt.record.rounds[1].agreed is True and rt.record.n_disagree == 0


def test_in_a_fleet_only_the_streaming_runtime_runs_units_before_their_reply() -> None:
    early: dict[str, int] = {}
    original = FleetDriver.run

    def spy(self: FleetDriver) -> Any:
        run = original(self)
        records = [e.record for e in run.episodes]
        early[name] = sum(1 for rec in records for u in rec.units
                          if (r := rec.rounds[u.source_round]).t_recv is not None
                          and u.t_issue < r.t_recv)
        # The simulated navigator streams what its reply then holds.
        assert not [r for rec in records for r in rec.rounds if r.agreed is False]
        return run

    FleetDriver.run = spy  # type: ignore[method-assign]
    try:
        for name in ("livevln-adaptive", "livevln-fleet"):
            fleet_point(load_profile("fleet-7b"), name, 4, _config(duration_s=60.0))
    finally:
        FleetDriver.run = original  # type: ignore[method-assign]
    assert early["livevln-adaptive"] == 0 and early["livevln-fleet"] > 0


def test_the_economy_releases_whole_replies_once_the_server_reports_queueing() -> None:
    threshold = make_config("livevln-fleet", "navida").economy_queue_s
    assert threshold is not None and threshold > 0
    busy = _fleet_runtime()
    quiet = _fleet_runtime()
    for rt, queue_s in ((busy, threshold), (quiet, 0.0)):
        rt.handle(Start(), 0.0)
        rt.poll(0.0)
        rt.handle(RequestSent(0), 0.0)
        rt.handle(ReplyReceived(0, (FORWARD, LEFT, RIGHT), queue_s=queue_s), 0.5)
        rt.poll(0.5)
    assert busy.economy and not quiet.economy
    # The bootstrap's psi (0.5 + 0.2) needs one 1 s unit: the quiet robot keeps a tail; the
    # busy one runs the whole reply before asking again.
    assert busy.record.rounds[0].guard == 3 and busy.tail == ()
    assert quiet.record.rounds[0].guard == 1 and quiet.tail == (LEFT, RIGHT)


def test_every_request_tells_its_navigator_when_its_reply_is_needed() -> None:
    """The driver passes the core's need_by on as NavRequest.need_by_s, seconds from the
    request: 0 for the bootstrap (the robot stands still), the released units' time under a
    guard, None for a refresh a held reply stands in for."""
    profile = load_profile("navida-g1")
    preset = PRESETS[profile.navigator]
    driver, _, _ = episode_driver("livevln-adaptive", profile,
                                  generate_route(0, 3, preset, "short"), 0)
    record = driver.run()
    requests = driver.trace.requests
    assert len(requests) == len(record.rounds) > 3
    assert requests[0].need_by_s == 0.0
    guarded = [r for r in requests[1:] if r.need_by_s is not None]
    assert guarded and all(r.need_by_s > 0 for r in guarded)
    refreshes = [r for r in requests if r.need_by_s is None]
    assert refreshes  # livevln-adaptive refreshes on this profile


def test_the_economy_starts_once_the_decode_runs_at_half_the_fastest_speed_seen() -> None:
    """Behind vLLM the queue time stays near zero under continuous batching; what shows the
    load is the decode's time between tokens (itl_s). The fastest one seen is carried with
    the latency budget into the robot's next episodes."""
    ratio = make_config("livevln-fleet", "navida").economy_itl_ratio
    assert ratio == 2.0

    def episode(itls: list[float], budget: Any = None) -> Runtime:
        rt = Runtime(make_config("livevln-fleet", "navida", ONE_S), budget=budget)
        rt.handle(Start(), 0.0)
        t = 0.0
        for i, itl in enumerate(itls):
            rt.poll(t)
            assert rt.in_flight == i
            rt.handle(RequestSent(i), t)
            t += 0.5
            rt.handle(ReplyReceived(i, (FORWARD,) * 3, queue_s=0.0, itl_s=itl), t)
            rt.poll(t)
            while rt.executing is not None and rt.in_flight is None:
                t += 1.0
                rt.handle(UnitDone(rt.executing), t)
                rt.poll(t)
                if rt.phase is Phase.DONE:
                    break
        return rt

    first = episode([0.010, 0.0003, 0.010, 0.011])  # one fast outlier is not the floor
    assert first.budget.itl_floor == pytest.approx(0.010) and not first.economy
    slow = episode([0.019, 0.021, 0.022], budget=first.budget)  # a median of 2.1x the fastest
    assert slow.economy and slow.budget.itl_floor == pytest.approx(0.010)
    assert not episode([0.019, 0.021, 0.022]).economy  # without the floor: 1.0x its own
    assert not episode([0.03, 0.03], budget=first.budget).economy  # too few replies to judge
    with pytest.raises(ConfigError, match="economy_itl_ratio"):
        make_config("livevln-fleet", "navida", economy_itl_ratio=1.0)


def test_serve_profile_prices_a_requests_prompt_history_as_virtual_time_does() -> None:
    """`serve --profile fleet-3b`: NaVIDA's prompt holds up to 9 images of the episode so
    far, so the same request costs more late in an episode than at its start."""
    from livevln.adapters.navigators.served import profile_delay
    from livevln.adapters.transport.protocol import Infer, Reset

    profile = load_profile("fleet-3b")
    assert profile.server is not None and profile.server.spread > 0
    seconds = profile_delay(dataclasses.replace(
        profile, server=dataclasses.replace(profile.server, spread=0.0)), 1.0)(Reset())
    first = seconds(Infer(0, 0.0, {}, steps_since_last=0), 3)  # 1 image in the prompt
    later = [seconds(Infer(i, 1.0 * i, {}, steps_since_last=4), 3) for i in range(1, 4)]
    # 4 more images in the prompt cost 4 x 400 tokens x 100 us = 0.16 s, far beyond the
    # network's noise (sigma 0.012 s)
    assert later[0] > first + 0.1  # 5 images
    assert later[1] > later[0] + 0.1  # 9 images: the window is full
    assert later[2] == pytest.approx(later[1], abs=0.05)  # still 9 (network noise only)
