"""``livevln profile fit``: the empirical distribution, fits of logs and CSVs, and a fitted
profile that reproduces the real-time run it was fitted from."""

from __future__ import annotations

import json
import math
import random
import re
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from livevln.adapters.timemodel import ProfileError, builtin_profiles, load_profile, parse_profile
from livevln.adapters.timemodel.fit import fit_profile, lognormal_mle, outlier_mode, regress
from livevln.adapters.timemodel.measured import Measured, Request, UnitRun, from_csv
from livevln.adapters.timemodel.profile import MAX_EMPIRICAL_VALUES, Distribution
from livevln.cli.main import main
from livevln.core.units import ActionUnit, Kind

DOCS = Path(__file__).resolve().parents[1] / "docs"
BASE = {"name": "e", "navigator": "navida", "sense": {"median_s": 0.01, "spread": 0.1},
        "units": {"forward": {"per_step_s": 0.5}, "turn": {"per_step_s": 0.5}}}


def _with_inference(**inference: object) -> dict[str, object]:
    return {**BASE, "inference": inference}


# ---- the empirical distribution ---------------------------------------------------------


def test_an_empirical_distribution_resamples_its_values_uniformly() -> None:
    values = [0.3, 0.5, 0.9, 2.0]
    dist = parse_profile(_with_inference(distribution="empirical", values=values)).inference
    assert dist.kind == "empirical" and dist.median_s == pytest.approx(0.7)
    rng = random.Random(1)
    draws = [dist.sample(rng) for _ in range(8000)]
    assert set(draws) == set(values)
    for v in values:  # each about a quarter of the draws
        assert abs(draws.count(v) / len(draws) - 0.25) < 0.03


def test_smoothing_spreads_the_draws_around_the_values_keeping_their_mean() -> None:
    values = (0.4, 0.6, 1.0)
    dist = Distribution("empirical", 0.6, 0.1, values)
    rng = random.Random(2)
    draws = [dist.sample(rng) for _ in range(20000)]
    assert not set(draws) & set(values)
    assert statistics.fmean(draws) == pytest.approx(dist.mean(), rel=0.02)
    assert dist.mean() > statistics.fmean(values)  # the kernel's exp(s^2 / 2)
    assert min(draws) > 0 and min(draws) < 0.4 < max(draws)


def test_an_empirical_profile_simulates() -> None:
    profile = parse_profile(_with_inference(distribution="empirical", values=[0.2, 0.3],
                                            per_frame_s=0.1))
    timing = profile.for_episode(0, 0)
    draws = {round(timing.inference_s(frames=2, units=1, t=0.0), 9) for _ in range(200)}
    assert draws == {0.4, 0.5}


@pytest.mark.parametrize(("inference", "message"), [
    ({"distribution": "empirical"}, "field 'inference.values' is missing"),
    ({"distribution": "empirical", "values": []}, "field 'inference.values' must be a non-empty"),
    ({"distribution": "empirical", "values": [0.1, "x"]}, "got 'x' at index 1"),
    ({"distribution": "empirical", "values": [0.1, -1.0]}, "got -1.0 at index 1"),
    ({"distribution": "empirical", "values": [0.1], "median_s": 0.1},
     "field 'inference.median_s' must not be given"),
    ({"distribution": "empirical", "values": [0.1], "spread": 3.0}, "inference.spread"),
    ({"distribution": "empirical", "values": [0.1] * (MAX_EMPIRICAL_VALUES + 1)},
     f"at most {MAX_EMPIRICAL_VALUES}"),
])
def test_a_bad_empirical_table_is_refused_naming_the_field(inference: dict[str, object],
                                                          message: str) -> None:
    with pytest.raises(ProfileError, match=re.escape(message)):
        parse_profile(_with_inference(**inference), "my.toml")


# ---- the fits -----------------------------------------------------------------------------


def test_the_lognormal_fit_finds_the_parameters_of_its_data() -> None:
    rng = random.Random(3)
    values = [0.4 * math.exp(rng.gauss(0.0, 0.3)) for _ in range(4000)]
    median, sigma = lognormal_mle(values)
    assert median == pytest.approx(0.4, rel=0.03)
    assert sigma == pytest.approx(0.3, rel=0.05)
    assert outlier_mode(values) == []  # a long sample of one lognormal has no stall mode


def test_the_per_frame_term_is_fitted_and_stalls_do_not_bend_it() -> None:
    rng = random.Random(4)
    requests = [Request(0.15 * math.exp(rng.gauss(0, 0.15)) + 0.12 * f
                        + (2.0 if i % 20 == 0 else 0.0), f, 2)
                for i, f in enumerate(rng.randint(1, 9) for _ in range(300))]
    notes: list[str] = []
    per_frame, per_unit, model = regress(requests, load_profile("navida-g1"), notes)
    assert per_frame == pytest.approx(0.12, rel=0.05)
    assert per_unit == load_profile("navida-g1").per_unit_s  # one unit count: not fitted
    assert statistics.median(model) == pytest.approx(0.15, rel=0.06)
    assert len(outlier_mode(model)) == 15


def _log_like(units: list[UnitRun]) -> Measured:
    rng = random.Random(9)
    requests = [Request(0.3 * math.exp(rng.gauss(0, 0.1)), 1, 2) for _ in range(20)]
    return Measured("test", sense=[0.02] * 20, requests=requests, units=units,
                    handoffs=[0.05] * 20)


def test_unit_durations_set_the_motion_limits_the_log_shows() -> None:
    units = [UnitRun("forward", s, 0.3 + 0.5 * s) for s in (1, 2, 3) for _ in range(4)]
    units += [UnitRun("turn", 1, 0.9)] * 5
    result = fit_profile(_log_like(units), load_profile("navida-g1"), "fast")
    motion = result.profile.motion
    assert motion is not None and motion.handoff_s == pytest.approx(0.05)
    assert motion.forward.max_velocity == pytest.approx(0.25 / 0.5)
    for steps in (1, 2, 3):
        assert motion.discrete_s(ActionUnit(Kind.FORWARD, steps)) == pytest.approx(
            0.3 + 0.5 * steps, rel=0.01)
    assert motion.discrete_s(ActionUnit(Kind.TURN_LEFT, 1)) == pytest.approx(0.9, rel=0.01)


def test_durations_the_base_motion_cannot_take_become_unit_tables() -> None:
    units = [UnitRun("turn", 1, 0.1)] * 5  # less than navida-g1's dispatch and settling
    result = fit_profile(_log_like(units), load_profile("navida-g1"), "odd")
    assert result.profile.motion is None
    turn = result.profile.turn
    assert turn.overhead_s + turn.per_step_s == pytest.approx(0.1)
    assert "--motion continuous needs one" in result.text.replace("\n# ", " ")  # it says why


def _csv(path: Path, values: list[float], header: str = "round_trip_s") -> Path:
    path.write_text(header + "\n" + "\n".join(f"{v:.4f}" for v in values) + "\n")
    return path


def _twenty(stalls: int) -> list[float]:
    rng = random.Random(5)
    values = [0.6 * math.exp(rng.gauss(0.0, 0.2)) for _ in range(20 - stalls)]
    values += [0.6 * math.exp(rng.gauss(0.0, 0.2)) + 1.5 for _ in range(stalls)]
    rng.shuffle(values)
    return values


def test_twenty_latencies_fit_a_profile_with_their_stalls_as_spikes(tmp_path: Path) -> None:
    values = _twenty(stalls=2)
    out = tmp_path / "mine.toml"
    assert main(["profile", "fit", "--csv", str(_csv(tmp_path / "l.csv", values)),
                 "--out", str(out)]) == 0
    profile = load_profile(out)
    assert profile.name == "mine" and profile.navigator == "navida"
    assert profile.spike_probability == pytest.approx(2 / 20)
    assert profile.spike_extra_s == pytest.approx(1.5, rel=0.2)
    assert profile.inference.kind == "lognormal"
    assert profile.inference.median_s == pytest.approx(0.6, rel=0.15)
    assert 0.08 < profile.inference.spread < 0.4
    assert profile.sense.median_s == 0.0 and profile.network.median_s == 0.0
    assert profile.per_frame_s == 0.0  # nothing says what a request carried
    text = out.read_text()
    assert "cannot be split" in text  # the split is stated in the file


def test_twenty_latencies_without_stalls_have_no_spikes(tmp_path: Path) -> None:
    measured = from_csv(_csv(tmp_path / "l.csv", _twenty(stalls=0)))
    result = fit_profile(measured, load_profile("navida-g1"), "calm")
    assert result.profile.spike_probability == 0.0
    assert "[spikes]" not in result.text.split("\nname =")[1]


def test_empirical_writes_the_measured_values_and_drops_the_spikes(tmp_path: Path) -> None:
    values = _twenty(stalls=2)
    out = tmp_path / "emp.toml"
    assert main(["profile", "fit", "--csv", str(_csv(tmp_path / "l.csv", values)),
                 "--out", str(out), "--empirical", "--smooth", "0.05"]) == 0
    profile = load_profile(out)
    assert profile.inference.kind == "empirical" and profile.inference.spread == 0.05
    assert sorted(profile.inference.values) == sorted(round(v, 4) for v in values)
    assert profile.spike_probability == 0.0  # the stalls are among the values


def test_more_values_than_a_profile_holds_keep_their_quantiles(tmp_path: Path) -> None:
    rng = random.Random(8)
    values = [0.5 * math.exp(rng.gauss(0.0, 0.3)) for _ in range(MAX_EMPIRICAL_VALUES * 2 + 7)]
    result = fit_profile(from_csv(_csv(tmp_path / "many.csv", values)),
                         load_profile("navida-g1"), "many", empirical=True)
    kept = sorted(result.profile.inference.values)
    assert len(kept) == MAX_EMPIRICAL_VALUES
    for q in (0.05, 0.5, 0.95):
        measured = sorted(values)[int(q * len(values))]
        assert kept[int(q * len(kept))] == pytest.approx(measured, rel=0.01)


def test_named_columns_fit_each_part(tmp_path: Path) -> None:
    rng = random.Random(6)
    rows = [(0.03 * math.exp(rng.gauss(0, 0.1)), 0.05 * math.exp(rng.gauss(0, 0.4)),
             0.3 * math.exp(rng.gauss(0, 0.2))) for _ in range(200)]
    path = tmp_path / "parts.csv"
    path.write_text("# measured on my robot\nsense,network_s,inference\n"
                    + "".join(f"{a:.5f},{b:.5f},{c:.5f}\n" for a, b, c in rows))
    result = fit_profile(from_csv(path), load_profile("navida-g1"), "parts")
    for part, median, sigma in (("sense", 0.03, 0.1), ("network", 0.05, 0.4),
                                ("inference", 0.3, 0.2)):
        dist = getattr(result.profile, part)
        assert dist.median_s == pytest.approx(median, rel=0.1), part
        assert dist.spread == pytest.approx(sigma, rel=0.15), part


@pytest.mark.parametrize(("body", "message"), [
    ("s\n0.5\n0.4\nfast\n", "l.csv:4: 'fast' is not a number of seconds"),
    ("0.5\n0.4\n-0.1\n", "l.csv:3: '-0.1' is not a latency"),
    ("sense,inference\n0.1,0.5\n0.1\n", "l.csv:3: 1 values, the header names 2"),
    ("sense,gpu\n0.1,0.5\n", "l.csv:1: column 'gpu' is not one of sense, network, inference"),
    ("0.1,0.5\n", "l.csv:1: several columns need a header line"),
    ("latency\n0.5\n0.4\n", "l.csv: 2 measurements: at least 5"),
    ("sense,network\n" + "0.1,0.1\n" * 6, "no inference column"),
    ("# nothing\n\n", "l.csv: no measurements in it"),
])
def test_a_malformed_csv_is_one_line_naming_the_line(tmp_path: Path, body: str, message: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "l.csv").write_text(body)
    out = tmp_path / "x.toml"
    assert main(["profile", "fit", "--csv", str(tmp_path / "l.csv"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()  # nothing written


def test_an_out_file_it_did_not_write_is_refused(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    csv = _csv(tmp_path / "l.csv", _twenty(stalls=0))
    mine = tmp_path / "my-robot.toml"
    mine.write_text('name = "my-robot"\n')
    assert main(["profile", "fit", "--csv", str(csv), "--out", str(mine)]) == 2
    assert "refusing to overwrite it" in capsys.readouterr().err
    assert mine.read_text() == 'name = "my-robot"\n'
    fitted = tmp_path / "fitted.toml"
    assert main(["profile", "fit", "--csv", str(csv), "--out", str(fitted)]) == 0
    assert main(["profile", "fit", "--csv", str(csv), "--out", str(fitted)]) == 0  # its own


def test_a_file_that_is_not_a_log_is_refused(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x.jsonl").write_text("hello\n")
    assert main(["profile", "fit", str(tmp_path / "x.jsonl"), "--out",
                 str(tmp_path / "x.toml")]) == 2
    assert "x.jsonl: not a livevln event log" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    ((), "give event logs or --csv FILE"),
    (("--csv", "{csv}", "{log}"), "give event logs or --csv FILE"),
    (("--csv", "{csv}", "--smooth", "0.1"), "--smooth smooths the empirical"),
    (("--csv", "{csv}", "--base", "fleet-7b"), "--base fleet-7b: a [server] profile"),
    (("--csv", "{csv}", "--base", "nope"), "unknown profile 'nope'"),
    (("--csv", "{csv}", "--plot", "{csv}"), "--plot {csv}: expected a .png file"),
    (("{folder}",), "no *.jsonl event log in it"),
    (("{log}",), "a round or unit line is not one `livevln run` writes"),
])
def test_a_bad_command_line_is_one_line(tmp_path: Path, argv: tuple[str, ...], message: str,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    names = {"csv": str(_csv(tmp_path / "l.csv", _twenty(stalls=0))),
             "log": str(tmp_path / "bad.jsonl"), "folder": str(tmp_path)}
    (tmp_path / "bad.jsonl").write_text('{"line": "episode", "runtime": "blocking"}\n'
                                        '{"line": "round", "round": 0}\n')
    if "{folder}" in argv:
        (tmp_path / "bad.jsonl").unlink()
    out = tmp_path / "x.toml"
    filled = [a.format(**names) for a in argv]
    assert main(["profile", "fit", *filled, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message.format(**names) in err and err.count("\n") == 1, err
    assert not out.exists()


# ---- from a real-time run to a simulation of it ------------------------------------------


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four real-time blocking episodes: a server process and the client on loopback. Four:
    the oracle's pose error drifts in time, so a timing drawn anew may take an episode a
    round longer or shorter; over four, that is a few percent of N_round."""
    pytest.importorskip("mujoco")
    out = tmp_path_factory.mktemp("rt") / "run"
    done = subprocess.run([sys.executable, "-m", "livevln.cli.main", "loopback", "--runtimes",
                           "blocking", "--episodes", "4", "--time-scale", "0.05", "--quiet",
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out


def test_a_profile_fitted_to_a_realtime_run_reproduces_its_waiting_and_rounds(
        realtime_run: Path, tmp_path: Path) -> None:
    from livevln.eval.bench import BenchConfig, run_bench

    out = tmp_path / "robot.toml"
    assert main(["profile", "fit", str(realtime_run), "--out", str(out)]) == 0
    profile = load_profile(out)
    assert profile.motion is not None and profile.per_frame_s > 0  # both from the logs
    logged = json.loads((realtime_run / "navida-g1.json").read_text())
    docs, _ = run_bench(BenchConfig(runtimes=("blocking",), profiles=(str(out),),
                                    split="val_unseen", episodes=4, seed=0))
    real = logged["runtimes"]["blocking"]["episode_mean"]
    virtual = docs["robot"]["runtimes"]["blocking"]["episode_mean"]
    for key in ("t_wait", "n_round"):
        assert virtual[key] == pytest.approx(real[key], rel=0.10), key


def test_the_plot_compares_measured_and_fitted(realtime_run: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    png = tmp_path / "fit.png"
    assert main(["profile", "fit", str(realtime_run / "logs"), "--out",
                 str(tmp_path / "r.toml"), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


# ---- the docs --------------------------------------------------------------------------


def test_the_docs_count_the_shipped_profiles_from_the_code() -> None:
    words = ["zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine",
             "ten", "eleven", "twelve", "thirteen", "fourteen", "fifteen", "sixteen"]
    text = (DOCS / "profiles.md").read_text()
    said = re.search(r"(\w+) ship with the package", text)
    assert said is not None
    assert said.group(1).lower() == words[len(builtin_profiles())]
    rows = re.findall(r"^\| `([a-z0-9-]+)` \| (?:navida|streamvln) \|", text, flags=re.M)
    assert sorted(rows) == builtin_profiles()


def test_profile_fit_is_documented_with_its_options() -> None:
    text = (DOCS / "profiles.md").read_text()
    for option in ("--csv", "--base", "--empirical", "--smooth", "--plot", "--name"):
        assert option in text, option
