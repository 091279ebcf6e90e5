"""Fleets in virtual time: N robots of one runtime on one shared server, and its capacity.

Every robot runs episodes back to back, all of them queueing at one server (the profile's
``[server]``). Robot ``r``'s episodes are the same for every runtime and every fleet size
(episode indices ``r * 10000 + k``), and so are its start time and its timing draws: runtimes
are compared on the same work. The episodes that start in [``stagger_s``, ``duration_s``)
count, whatever their length; the robots go on with uncounted ones until the last counted one
has ended, so that every counted episode ran with the whole fleet beside it.
"""

from __future__ import annotations

import dataclasses
import functools
import html
import math
import random
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from livevln import __version__
from livevln.adapters.timemodel.profile import Profile
from livevln.adapters.timemodel.server import ServerModel, make_server
from livevln.core.errors import ConfigError
from livevln.core.metrics import continuity_metrics
from livevln.core.variants import PRESETS
from livevln.deploy.motion import Carried
from livevln.drivers.fleet import FleetDriver, FleetRun
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.routes import generate_route
from livevln.eval.runner import episode_driver
from livevln.eval.simulate import documents_json
from livevln.eval.tables import TableData, to_html, to_markdown
from livevln.files.atomic import run_folder, subfolder, write_text
from livevln.ports.timing import SharedServer

ROBOTS = (1, 2, 3, 4, 6, 8, 10, 12, 16, 24, 32, 48, 64)
EPISODE_STRIDE = 10_000  # robot r's k-th episode is episode r * EPISODE_STRIDE + k
METRICS = ("eta_wait", "t_wait_boot", "t_wait_after_boot", "n_miss", "n_request", "t_episode",
           "staleness")


@dataclass(frozen=True, slots=True)
class FleetConfig:
    runtimes: tuple[str, ...]
    robots: tuple[int, ...] = ROBOTS
    duration_s: float = 300.0  # fleet time each fleet size runs
    seed: int = 0
    seeds: int = 1  # each point is the mean over seeds seed .. seed + seeds - 1
    refine: bool = True  # also run every size between the capacity and the next size run
    eta_limit: float = 0.05  # the capacity: the most robots at eta_wait <= this
    stagger_s: float = 2.0  # robots start at uniform times in [0, stagger_s)
    max_batch: int | None = None  # overrides of the profile's [server]
    batch_window_s: float | None = None
    policy: str | None = None
    queue_report: str | None = None
    encode: str | None = None  # which images the server encodes (server.ENCODES)

    def __post_init__(self) -> None:
        if not self.runtimes:
            raise ConfigError("fleet: no runtime given")
        if not self.robots or min(self.robots) < 1:
            raise ConfigError(f"fleet: robot counts must be >= 1, got {list(self.robots)}")
        if self.seeds < 1:
            raise ConfigError(f"fleet: seeds must be >= 1, got {self.seeds}")
        if not self.duration_s > self.stagger_s >= 0:
            raise ConfigError(f"fleet: duration_s ({self.duration_s}) must be longer than the "
                              f"robots' staggered start ({self.stagger_s} s)")
        if not 0.0 < self.eta_limit < 1.0:
            raise ConfigError(f"fleet: eta_limit must be in (0, 1), got {self.eta_limit}")
        if self.max_batch is not None and self.max_batch < 1:
            raise ConfigError(f"fleet: max_batch must be >= 1, got {self.max_batch}")
        if self.batch_window_s is not None and self.batch_window_s < 0:
            raise ConfigError(f"fleet: batch_window_s must be >= 0, got {self.batch_window_s}")



def server_model(profile: Profile, config: FleetConfig) -> ServerModel:
    """The profile's ``[server]`` with the config's overrides; a profile without one, or with
    latency parts a fleet does not model, is refused."""
    if profile.server is None:
        raise ConfigError(f"profile {profile.name!r} has no [server] table: a fleet needs a "
                          "shared server model (shipped: fleet-3b, fleet-7b; docs/profiles.md)")
    unmodelled = [name for name, on in (
        ("[spikes]", profile.spike_probability > 0), ("[drift]", profile.drift_per_minute_s != 0),
        ("[warmup]", profile.warmup_extra_s > 0), ("[outage]", profile.outage_duration_s > 0))
        if on]
    if unmodelled:
        raise ConfigError(f"profile {profile.name!r}: a fleet does not model "
                          f"{', '.join(unmodelled)} beside [server]; remove them")
    changes: dict[str, Any] = {}
    if config.max_batch is not None:
        changes["max_batch"] = config.max_batch
    if config.batch_window_s is not None:
        changes["batch_window_s"] = config.batch_window_s
    if config.policy is not None:
        changes["policy"] = config.policy
    if config.queue_report is not None:
        changes["queue_report"] = config.queue_report
    if config.encode is not None:
        changes["encode"] = config.encode
    model = dataclasses.replace(profile.server, **changes)
    if model.batch_window_s > 0 and model.max_batch == 1:
        raise ConfigError(f"profile {profile.name!r}: a batching window needs max_batch > 1 "
                          "(a server of one request at a time has no company to wait for)")
    return model


def fleet_point(profile: Profile, runtime: str, robots: int, config: FleetConfig
                ) -> dict[str, Any]:
    """``robots`` robots of ``runtime`` on one server: the curve's point."""
    model = server_model(profile, config)
    server = make_server(model, seed=hash_seed(config.seed, robots))
    preset = PRESETS[profile.navigator]
    carried: list[Carried] = [{} for _ in range(robots)]  # each robot keeps its own model
    counts = [0] * robots
    fleet: FleetDriver

    def counted(start: float) -> bool:
        return config.stagger_s <= start < config.duration_s

    def next_episode(r: int) -> VirtualDriver | None:
        if fleet.now >= config.duration_s and not any(map(counted, fleet.running_starts())):
            return None
        k = counts[r]
        counts[r] += 1
        episode = generate_route(config.seed, r * EPISODE_STRIDE + k, preset, "short")
        driver, _, _ = episode_driver(runtime, profile, episode, config.seed,
                                      carried=carried[r], route=fleet)
        return driver

    starts = [random.Random(f"fleet:{config.seed}:{r}").uniform(0.0, config.stagger_s)
              for r in range(robots)]
    fleet = FleetDriver(server, next_episode, starts)
    run = fleet.run()
    return _point(robots, run, server, config.stagger_s, config.duration_s)


def _point(robots: int, run: FleetRun, server: SharedServer, t0: float, t1: float
           ) -> dict[str, Any]:
    """The counted episodes' means, and the server's load over [t0, t1)."""
    counted = [e for e in run.episodes if t0 <= e.t_start < t1 and e.record.t_end is not None]
    metrics = [continuity_metrics(e.record) for e in counted]
    out: dict[str, Any] = {"robots": robots, "episodes": len(counted)}
    for name in METRICS:
        out[name] = statistics.fmean(m[name] for m in metrics) if metrics else float("nan")
    within = [i for i, t in enumerate(run.arrived) if t0 <= t < t1]
    out["requests_per_s"] = len(within) / (t1 - t0)
    busy = server.busy_s(t1) - server.busy_s(t0)
    out["utilisation"] = min(1.0, busy / (t1 - t0))
    # What an episode costs the server at this load (a batch's time shared by its requests):
    # t_episode over it is how many robots would keep the server busy all the time.
    out["server_s_per_episode"] = (busy / len(within) * out["n_request"] if within and metrics
                                   else float("nan"))
    queues = sorted(run.queue_s[i] for i in within)
    out["queue_s_p50"] = _quantile(queues, 0.5)
    out["queue_s_p95"] = _quantile(queues, 0.95)
    out["batch_mean"] = statistics.fmean(run.batches[i] for i in within) if within else 0.0
    return out


def _quantile(ordered: list[float], q: float) -> float:
    if not ordered:
        return 0.0
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def hash_seed(seed: int, robots: int) -> int:
    return random.Random(f"server:{seed}:{robots}").getrandbits(32)


def seeds_point(profile: Profile, runtime: str, robots: int, config: FleetConfig
                ) -> dict[str, Any]:
    """The point's mean over the config's seeds (episodes: their sum), with each seed's
    waiting ratio (``eta_wait_by_seed``) and the worst (``eta_wait_max``)."""
    points = [fleet_point(profile, runtime, robots, dataclasses.replace(config, seed=s))
              for s in range(config.seed, config.seed + config.seeds)]
    out: dict[str, Any] = {"robots": robots, "episodes": sum(p["episodes"] for p in points)}
    for key in points[0]:
        if key not in out:
            out[key] = statistics.fmean(p[key] for p in points)
    by_seed = [p["eta_wait"] for p in points]
    out["eta_wait_by_seed"] = by_seed
    out["eta_wait_max"] = float("nan") if any(map(math.isnan, by_seed)) else max(by_seed)
    return out


def capacity(curve: list[dict[str, Any]], limit: float, key: str = "eta_wait") -> int:
    """The most robots of the curve whose waiting ratio, and every smaller fleet's, is within
    ``limit`` (0: not even one robot); ``key="eta_wait_max"``: on every seed."""
    best = 0
    for point in sorted(curve, key=lambda p: p["robots"]):
        if not point[key] <= limit:
            break
        best = point["robots"]
    return best


def _refine(curve: list[dict[str, Any]], key: str, limit: float,
            run: Callable[[int], dict[str, Any]]) -> None:
    """Run the sizes between the curve's capacity on ``key`` and the next size it has, up
    to the first one over ``limit``, so that the capacity is exact to one robot."""
    best = capacity(curve, limit, key)
    above = min((p["robots"] for p in curve if p["robots"] > best), default=None)
    if above is None:
        return
    for n in range(best + 1, above):
        curve.append(run(n))
        if not curve[-1][key] <= limit:
            break
    curve.sort(key=lambda p: p["robots"])


def fleet_json(docs: Sequence[dict[str, Any]]) -> str:
    """What ``livevln fleet --json`` writes (``documents_json``), a point without episodes
    having null where its means are not numbers."""
    return documents_json([_no_nan(doc) for doc in docs])


def _no_nan(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    return value


def run_fleet(profile: Profile, config: FleetConfig,
              progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Every runtime of ``config`` at every fleet size, then (``refine``) at every size
    between its capacity and the next size run, so that the capacity is exact: the
    ``livevln fleet --json`` document. ``progress`` gets each finished point's robots."""
    model = server_model(profile, config)
    runtimes: dict[str, Any] = {}
    sizes = sorted(set(config.robots))

    def point(name: str, n: int) -> dict[str, Any]:
        p = seeds_point(profile, name, n, config)
        if progress is not None:
            progress(n)
        return p

    for name in config.runtimes:
        curve = [point(name, n) for n in sizes]
        if config.refine:
            for key in ("eta_wait", "eta_wait_max"):
                _refine(curve, key, config.eta_limit, functools.partial(point, name))
        runtimes[name] = {"capacity": capacity(curve, config.eta_limit),
                          "capacity_every_seed": capacity(curve, config.eta_limit,
                                                          "eta_wait_max"),
                          "curve": curve}
    settings = {
        "profile": profile.to_dict(), "server": model.to_dict(),
        "runtimes": list(config.runtimes), "robots": sizes, "refine": config.refine,
        "duration_s": config.duration_s, "seed": config.seed, "seeds": config.seeds,
        "eta_limit": config.eta_limit,
        "stagger_s": config.stagger_s, "scenario": "fleet (simulated)",
        "livevln_version": __version__,
    }
    return {"config": settings, "runtimes": runtimes}


# ---- output ---------------------------------------------------------------------------------

CURVE_COLUMNS = (
    ("robots", "robots", "{:d}"),
    ("eta_wait", "eta_wait", "{:.1%}"),
    ("eta_wait_max", "worst seed", "{:.1%}"),
    ("t_wait_boot", "bootstrap wait s", "{:.2f}"),
    ("t_wait_after_boot", "T_wait after boot s", "{:.3f}"),
    ("n_miss", "misses", "{:.2f}"),
    ("n_request", "requests/episode", "{:.1f}"),
    ("requests_per_s", "requests/s", "{:.2f}"),
    ("utilisation", "utilisation", "{:.0%}"),
    ("server_s_per_episode", "server s/episode", "{:.2f}"),
    ("queue_s_p50", "queue p50 s", "{:.2f}"),
    ("queue_s_p95", "queue p95 s", "{:.2f}"),
    ("batch_mean", "batch", "{:.1f}"),
    ("staleness", "staleness s", "{:.2f}"),
    ("episodes", "episodes", "{:d}"),
)


def fleet_tables(doc: dict[str, Any]) -> list[TableData]:
    """The capacity of every runtime, then each runtime's curve."""
    cfg = doc["config"]
    name = cfg["profile"]["name"]
    limit = cfg["eta_limit"]
    summary = TableData(
        f"{name}: robots per server at eta_wait <= {limit:.0%} (simulated, "
        f"{cfg['duration_s']:.0f} s of fleet time per size, mean of {cfg['seeds']} seed(s))",
        ["runtime", "capacity", "on every seed", "eta_wait at 1 robot",
         "requests/s at 1 robot"])
    tables = [summary]
    for runtime, entry in doc["runtimes"].items():
        curve = entry["curve"]
        one = next((p for p in curve if p["robots"] == 1), None)
        summary.rows.append([runtime, str(entry["capacity"]), str(entry["capacity_every_seed"]),
                             "-" if one is None else f"{one['eta_wait']:.1%}",
                             "-" if one is None else f"{one['requests_per_s']:.2f}"])
        table = TableData(f"{name}, {runtime}: per fleet size",
                          [title for _, title, _ in CURVE_COLUMNS])
        for point in curve:
            table.rows.append([fmt.format(point[key]) for key, _, fmt in CURVE_COLUMNS])
        tables.append(table)
    return tables


def capacity_figure(doc: dict[str, Any], path: Path) -> Path:
    """eta_wait against robots per runtime, the limit drawn (needs matplotlib)."""
    from livevln.eval.plots import capacity_chart

    cfg = doc["config"]
    curves: dict[str, Sequence[tuple[int, float]]] = {
        name: [(int(p["robots"]), float(p["eta_wait"])) for p in entry["curve"]]
        for name, entry in doc["runtimes"].items()}
    return capacity_chart(curves, cfg["eta_limit"], path,
                          f"{cfg['profile']['name']}: waiting ratio by fleet size (simulated)")


FLEET_JSON = "fleet.json"


def build_fleet_report(out: Path, docs: Sequence[dict[str, Any]], command: str) -> Path:
    """fleet.json (one document, or a list for several profiles), tables.md,
    img/capacity-<profile>.png and report.html; returns the HTML path."""
    img = subfolder(run_folder(out), "img")
    write_text(out / FLEET_JSON, fleet_json(docs))
    parts = ["# livevln fleet tables", ""]
    sections = []
    for doc in docs:
        name = doc["config"]["profile"]["name"]
        tables = fleet_tables(doc)
        parts += [to_markdown(t) for t in tables]
        figure = capacity_figure(doc, img / f"capacity-{name}.png")
        sections.append(f"<h2>Profile {html.escape(name)}</h2>"
                        + "".join(to_html(t) for t in tables)
                        + f'<p><img src="img/{html.escape(figure.name)}" '
                          f'alt="capacity curves of {html.escape(name)}"></p>')
    write_text(out / "tables.md", "\n".join(parts))
    page = (f"<!doctype html><meta charset=utf-8><title>livevln fleet</title>"
            f"<h1>livevln fleet</h1><p>Command: <code>{html.escape(command)}</code><br>"
            f"livevln {html.escape(__version__)}; robots sharing one server in virtual time: "
            "every number on this page is simulated.</p>" + "".join(sections))
    return write_text(out / "report.html", page)
