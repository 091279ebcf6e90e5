"""``livevln profile fit``: a profile TOML fitted to a robot's own event logs or latencies."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from livevln.cli.options import _finite
from livevln.core.errors import ConfigError

FIT_MARK = b"livevln profile fit"
"""In the first line of every profile ``profile fit`` writes: such a file may be replaced."""

FIT_EPILOG = """what is fitted (docs/profiles.md, "Fitting a profile"):
  logs   [sense] from t_send - t_sense of every round; [inference] from l_infer =
         t_recv - t_send (network and model time together: [network] is 0), minus
         per_frame_s * frames + per_unit_s * units fitted by least squares; unit
         durations (discrete motion) and the handoff's dead time into [motion]
  CSV    one column: the whole latency of a request, all of it in [inference]; or
         columns named sense, network, inference, each its own table
  both   lognormal by maximum likelihood; a clear outlier mode of the model time
         (>= 2x the median and 4 robust sigmas) becomes [spikes]; --empirical writes
         the measured values instead (resampled, smoothed by --smooth)

examples:
  livevln profile fit runs/run --out my-robot.toml --plot my-robot.png
  livevln profile fit --csv latencies.csv --base navida-g1 --out my-robot.toml
  livevln simulate --profile my-robot.toml --runtimes blocking,livevln
"""


def _smooth(text: str) -> float:
    value = _finite(text)
    if not 0.0 <= value <= 2.0:
        raise argparse.ArgumentTypeError(f"expected a sigma of the log in 0..2, got {text!r}")
    return value


def _name(text: str) -> str:
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", text):
        raise argparse.ArgumentTypeError(f"expected a name of letters, digits, '.', '_' and "
                                         f"'-' (at most 64), got {text!r}")
    return text


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``profile``'s subcommands (``fit``)."""
    profile = sub.add_parser(
        "profile", help="fit a time-model profile to your robot's logs or latencies",
        description="Time-model profiles of your own robot (docs/profiles.md).")
    commands = profile.add_subparsers(dest="profile_command", required=True, metavar="COMMAND",
                                      help="fit: write a profile fitted to your measurements")
    fit = commands.add_parser(
        "fit", help="write a profile TOML fitted to event logs or a CSV of latencies",
        description=(
            "Fit a profile to what your robot measured: the JSONL event logs of `livevln run` "
            "(files, or run folders whose logs/ holds them) or a CSV of latencies in seconds "
            "(--csv), so that `simulate` and `bench` answer what each runtime would do on "
            "your robot. Writes --out (a profile `load_profile` reads, its comments saying "
            "what was fitted and what was kept from --base) and prints what it fitted. Exits "
            "0 when the profile was written, 2 on a bad option, file or line (named)."),
        epilog=FIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    fit.add_argument("logs", nargs="*", type=Path, metavar="LOG",
                     help="event logs (*.jsonl) or run folders of `livevln run` or "
                          "`livevln loopback`, real-time runs")
    fit.add_argument("--csv", type=Path, default=None, metavar="FILE",
                     help="measured latencies instead of logs: one column of whole latencies "
                          "(capture to reply), or columns named sense, network, inference; a "
                          "header line, blank lines and '#' lines are allowed")
    fit.add_argument("--out", type=Path, required=True, metavar="FILE.toml",
                     help="the profile to write (an existing file only if `profile fit` "
                          "wrote it)")
    fit.add_argument("--base", default=None, metavar="PROFILE",
                     help="profile name or .toml path giving what the measurements do not: "
                          "the navigator, max_frames, relative_noise, the [motion] "
                          "controller and, for a CSV, the unit durations (default: the "
                          "profile the logs' run used if it ships, else navida-g1)")
    fit.add_argument("--name", type=_name, default=None,
                     help="the profile's name (default: --out's file name without .toml)")
    fit.add_argument("--empirical", action="store_true",
                     help="write the measured values (empirical distributions, resampled) "
                          "instead of the fitted lognormals and [spikes]")
    fit.add_argument("--smooth", type=_smooth, default=0.0, metavar="SIGMA",
                     help="--empirical: smooth the resampling, each draw a measured value "
                          "times exp(N(0, SIGMA)) (default: 0, the values themselves)")
    fit.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                     help="also draw the measured CDFs against the fitted lognormal and "
                          "empirical models (needs the [report] extra: matplotlib)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    return fit(args.logs, args.csv, args.out, args.base, args.name, args.empirical,
               args.smooth, args.plot)


def _check_out(path: Path, option: str, suffix: str, ours: bytes | None) -> None:
    from livevln.cli.outputs import check_file

    if path.suffix.lower() != suffix:
        raise ConfigError(f"{option} {path}: expected a {suffix} file")
    check_file(path, option, "a profile written by `livevln profile fit`" if ours
               else "a PNG image", (lambda head: ours in head) if ours
               else (lambda head: head.startswith(b"\x89PNG")))


def fit(logs: list[Path], csv: Path | None, out: Path, base_name: str | None,
        name: str | None, empirical: bool, smooth: float, plot: Path | None) -> int:
    """``livevln profile fit``: read, fit, write the profile (and the plot); 0."""
    from livevln.adapters.timemodel.fit import fit_profile
    from livevln.adapters.timemodel.measured import from_csv, from_logs
    from livevln.adapters.timemodel.profile import builtin_profiles, load_profile
    from livevln.files.atomic import write_text

    if bool(logs) == (csv is not None):
        raise ConfigError("give event logs or --csv FILE (one of them)")
    if smooth > 0 and not empirical:
        raise ConfigError("--smooth smooths the empirical distributions: add --empirical")
    _check_out(out, "--out", ".toml", FIT_MARK)
    if plot is not None:
        from livevln.adapters.extras import require

        require("matplotlib", "profile fit --plot")
        _check_out(plot, "--plot", ".png", None)
    measured = from_logs(logs) if csv is None else from_csv(csv)
    if base_name is None:
        base_name = measured.profile if measured.profile in builtin_profiles() else "navida-g1"
    base = load_profile(base_name)
    if base.server is not None:
        raise ConfigError(f"--base {base_name}: a [server] profile models a shared server; "
                          "fit against a profile with [inference]")
    result = fit_profile(measured, base, name or out.stem, empirical=empirical, smooth=smooth)
    write_text(out, result.text)
    p = result.parametric
    spikes = (f", spikes {p.spike_probability:.1%} of requests +{p.spike_extra_s:.3f} s"
              if p.spike_probability > 0 else ", no outlier mode")
    print(f"fitted {result.measured.source}, base {base.name}:")
    for part, dist in (("sense", p.sense), ("network", p.network), ("inference", p.inference)):
        if dist.kind == "constant":
            print(f"  {part:<10} 0 (not measured separately)")
        else:
            print(f"  {part:<10} lognormal median {dist.median_s:.4f} s, spread "
                  f"{dist.spread:.3f}" + (spikes if part == "inference" else ""))
    print(f"  per frame  {result.per_frame_s:.4f} s, per unit {result.per_unit_s:.4f} s")
    if p.motion is not None:
        print(f"  motion     forward {p.motion.forward.max_velocity:.3f} m/s, turn "
              f"{p.motion.turn.max_velocity:.3f} rad/s, handoff {p.motion.handoff_s:.3f} s")
    else:
        print(f"  units      forward {p.forward.overhead_s:.3f} + {p.forward.per_step_s:.3f} s "
              f"a step, turn {p.turn.overhead_s:.3f} + {p.turn.per_step_s:.3f} s a step")
    print(f"wrote {out} ({'empirical' if empirical else 'lognormal'}); simulate on it: "
          f"livevln simulate --profile {out}")
    if plot is not None:
        from livevln.eval.fitplot import plot_fit

        plot_fit(result, plot)
        print(f"wrote {plot} (measured against the fitted CDFs)")
    return 0
