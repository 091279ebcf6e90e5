"""``livevln bench``: the benchmark matrix on the embedded MuJoCo world (``demo`` runs it too)."""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path

from livevln import __version__
from livevln.cli.console import make_console
from livevln.cli.options import (
    BASES,
    _floor_option,
    _format_option,
    _index,
    _motion_options,
    _names,
    _positive,
    _runtime_list,
    _runtimes_epilog,
    _scale,
    with_floor,
)
from livevln.cli.progress import progress
from livevln.core.errors import ConfigError
from livevln.core.variants import VARIANTS


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``bench``'s options."""
    bench = sub.add_parser(
        "bench",
        help="benchmark matrix on the embedded MuJoCo world (task and continuity metrics)",
        description=(
            "Run runtimes x profiles x episodes on the embedded world: generated apartments, "
            "an oracle navigator with perception noise (or a learned one: --navigator), "
            "actuation noise. The same episodes and seeds for every runtime. Writes one JSON "
            "per profile, episodes.csv, tables.md, manifest.json and report.html into --out."
        ),
        epilog=_runtimes_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bench.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                       default=tuple(VARIANTS),
                       help="comma-separated runtimes, or 'all' (default: all)")
    bench.add_argument("--profile", "--profiles", dest="profiles", type=_names("profile"),
                       default="navida-g1,streamvln-g1",
                       help="comma-separated profile names or .toml paths "
                            "(default: navida-g1,streamvln-g1)")
    bench.add_argument("--split", default="val_unseen",
                       help="shipped split (val_seen, val_unseen) or a VLN-CE .json.gz file "
                            "(default: val_unseen)")
    bench.add_argument("--episodes", type=_positive, default=None,
                       help="use the first N episodes of the split (default: all)")
    bench.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    bench.add_argument("--workers", type=_positive, default=None,
                       help="worker processes; with --ray alone, the CPUs of the Ray instance "
                            "it starts (default: 1; with --ray alone, every core)")
    bench.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                       help="run the tasks as Ray tasks (needs the [ray] extra): alone, on a "
                            "Ray instance started on this machine and shut down after; with "
                            "ADDRESS (auto, host:6379, ray://host:10001), on that running "
                            "cluster, whose CPUs decide (no --workers) and whose nodes have "
                            "livevln[sim] installed. The results are those of a run without "
                            "--ray; only the manifest's timing, workers and ray differ")
    bench.add_argument("--out", type=Path, default=Path("runs/bench"),
                       help="run folder: new or empty, or an earlier bench run's with --force "
                            "(any other folder is refused) (default: runs/bench)")
    bench.add_argument("--force", action="store_true",
                       help="replace the earlier bench run in --out: the files it wrote (its "
                            "JSON, episodes.csv, tables.md, report.html, img/*.png) are "
                            "removed once the new run is done, before its files are written; "
                            "files bench did not write stay")
    bench.add_argument("--noise-scale", type=_scale, default=1.0, metavar="F",
                       help="multiply every noise (pose estimate, goal grounding, actuation) by "
                            "F >= 0; 0 is a noiseless oracle (default: 1)")
    _format_option(bench)
    bench.add_argument("--report-episode", type=_index, default=0, metavar="N",
                       help="episode shown in the report's timeline and trajectory (default: 0)")
    _motion_options(bench, "committed units are crossed at speed; with --base velocity the "
                           "corner cut of --blend-turns and any collision are measured",
                    blend=True)
    bench.add_argument("--navigator", type=_navigator, default="oracle",
                       metavar="oracle|learned:PATH|learned-skip:PATH",
                       help="oracle: the geodesic planner with perception and grounding noise, "
                            "from poses (fast); learned:PATH: the learned navigator's "
                            "checkpoint (.pt, needs torch; `python -m livevln.learn.train fit` "
                            "writes one), driving from RGB-D frames rendered at 128x96, loaded "
                            "once by each worker (with --ray, PATH must exist on every node), "
                            "the committed prefix forced into its decoder; learned-skip:PATH: "
                            "the same without the prefix (the runtimes' skip mode) "
                            "(default: oracle)")
    bench.add_argument("--base", choices=BASES, default="units",
                       help="units: each unit is timed by the motion model and applied to "
                            "the robot at its end; velocity: the robot is a velocity base "
                            "whose control loop and physics run in virtual time (sliding "
                            "along walls, collisions from the physics; reports "
                            "path_deviation; needs a profile with [motion]) (default: units)")
    _floor_option(bench)


def _navigator(text: str) -> str:
    """``--navigator``: checked here, so that a bad one is a usage error before any work."""
    from livevln.eval.navigators import parse_navigator

    try:
        return parse_navigator(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def dispatch(args: argparse.Namespace, command: str) -> int:
    return bench(with_floor(args.runtimes, args.floor), args.profiles, args.split,
                 args.episodes, args.seed, args.workers, args.out, args.report_episode,
                 command, args.noise_scale, args.motion, args.base, args.blend_turns, args.fmt,
                 args.ray, args.force, args.navigator)


def bench(runtimes: tuple[str, ...], profiles: Sequence[str], split: str,
          episodes: int | None, seed: int, workers: int | None, out: Path,
          report_episode: int, command: str, noise_scale: float = 1.0,
          motion: str = "discrete", base: str = "units", blend_turns: bool = False,
          fmt: str = "table", ray: str | None = None, force: bool = True,
          navigator: str = "oracle") -> int:
    """Run the matrix and write its folder; ``force``: an earlier bench run there is replaced
    (its files removed first; ``bench`` refuses one without --force before this runs)."""
    from livevln.cli.outputs import bench_manifest
    from livevln.deploy.motion import parse_mode
    from livevln.eval.bench import BenchConfig, clear_run, run_bench, write_run
    from livevln.eval.report import build_report
    from livevln.eval.tables import render_tables, tables_for
    from livevln.eval.world_runner import scaled_noise
    from livevln.world.episodes import check_episodes, load_episodes

    chosen = load_episodes(split)[: episodes]
    n_eps = len(chosen)
    if report_episode >= n_eps:
        raise ConfigError(f"--report-episode must be in 0..{n_eps - 1} (the episodes run), "
                          f"got {report_episode}")
    check_episodes(chosen)
    console = make_console(stderr=fmt != "table")
    if workers is None and ray is None:
        workers = 1
    elif workers is None and ray == "local":  # a Ray instance started here: every core
        workers = os.cpu_count() or 1
    # a joined Ray cluster: its CPUs decide (BenchConfig refuses --workers N > 1 there)
    config = BenchConfig(runtimes=runtimes, profiles=tuple(profiles), split=split,
                         episodes=episodes, seed=seed, workers=workers or 1,
                         blend_turns=blend_turns, world=scaled_noise(noise_scale),
                         motion=parse_mode(motion), base=base, ray=ray, navigator=navigator)
    with progress("bench") as shown:
        advance = shown.task(",".join(profiles), len(runtimes) * len(profiles) * n_eps)
        docs, timing = run_bench(config, advance)
    manifest = {"command": command, "livevln_version": __version__,
                "config": {"runtimes": list(runtimes), "profiles": list(profiles),
                           "split": split, "episodes": n_eps, "seed": seed,
                           "workers": workers, "ray": ray, "noise_scale": noise_scale,
                           "motion": motion, "blend_turns": blend_turns, "base": base,
                           "navigator": navigator}}
    earlier = bench_manifest(out) if force else None
    if earlier is not None:
        clear_run(out, earlier)
    write_run(out, docs, timing, manifest)
    render_tables([t for doc in docs.values() for t in tables_for(doc)], fmt, make_console())
    html_path = build_report(out, docs, manifest, episode=report_episode)
    console.print(
        f"{timing['episodes']:.0f} episodes in {timing['wall_s']:.1f} s with "
        f"{timing['workers']:.0f} worker(s){' on Ray' if ray else ''}: "
        f"{timing['episodes_per_s']:.2f} episodes/s, "
        f"{timing['episodes_per_s_per_worker']:.2f} per worker")
    console.print(f"results in {out}/ (JSON per profile, episodes.csv, tables.md); "
                  f"report: {html_path}")
    return 0
