"""Time-model profiles: the shipped files, the documented example, and clear errors."""

from __future__ import annotations

import re
import statistics
import tomllib
from pathlib import Path

import pytest

from livevln.adapters.timemodel import ProfileError, builtin_profiles, load_profile, parse_profile
from livevln.adapters.timemodel.profile import Distribution
from livevln.cli.main import main
from livevln.core.units import FORWARD, ActionUnit, Kind

DOC = Path(__file__).resolve().parents[1] / "docs" / "profiles.md"


def doc_example() -> str:
    blocks = re.findall(r"```toml[^\n]*\n(.*?)```", DOC.read_text(), flags=re.S)
    assert blocks, "docs/profiles.md lost its worked example"
    return blocks[0]


def test_all_shipped_profiles_load() -> None:
    names = builtin_profiles()
    assert {"navida-g1", "streamvln-g1", "wifi-jitter", "cloud", "spiky", "drift"} <= set(names)
    for name in names:
        profile = load_profile(name)
        assert profile.name == name
        # A model time: the [inference] distribution, or a shared server's pass of one request.
        assert profile.inference.median_s > 0 or (
            profile.server is not None and profile.server.alone_s(1, 1, 1) > 0)


def test_documented_example_loads_and_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    path = tmp_path / "my-robot.toml"
    path.write_text(doc_example())
    profile = load_profile(path)
    assert profile.name == "my-robot" and profile.spike_probability == 0.03
    assert profile.turn.per_step_s == 0.7
    assert main(["simulate", "--profile", str(path), "--runtimes", "blocking,livevln",
                 "--episodes", "3"]) == 0
    assert "my-robot" in capsys.readouterr().out


def _broken(edit: str, replacement: str) -> dict[str, object]:
    text = doc_example()
    assert edit in text
    return tomllib.loads(text.replace(edit, replacement))


@pytest.mark.parametrize(
    ("edit", "replacement", "message"),
    [
        ("median_s = 0.30", 'median_s = "fast"', "field 'inference.median_s' must be a number"),
        ("median_s = 0.30", "median_s = -1.0", "field 'inference.median_s' must be between"),
        ('navigator = "navida"', 'navigator = "gpt"', "field 'navigator' must be one of"),
        ('name = "my-robot"\n', "", "field 'name' is missing"),
        ("[units.turn]\nper_step_s = 0.7\n", "[units.turn]\n",
         "field 'units.turn.per_step_s' is missing"),
        ("probability = 0.03", "probability = 1.5", "field 'spikes.probability' must be between"),
        ('distribution = "lognormal"\nmedian_s = 0.30',
         'distribution = "gamma"\nmedian_s = 0.30',
         "field 'inference.distribution' must be one of"),
        ("extra_s = 1.0", "extra_s = 1.0\nextra = 2", "unknown field(s) 'spikes.extra'"),
        ("version = 1", "version = 7", "field 'version' must be between"),
        ("per_frame_s = 0.08", "per_frame_s = true",
         "field 'inference.per_frame_s' must be a number"),
        ("median_s = 0.30", "median_s = nan",
         "field 'inference.median_s' must be a finite number, got nan"),
        ("extra_s = 1.0", "extra_s = inf", "field 'spikes.extra_s' must be a finite number"),
        ("[units.turn]\nper_step_s = 0.7", "[units.turn]\nper_step_s = -inf",
         "field 'units.turn.per_step_s' must be a finite number"),
    ],
)
def test_a_malformed_profile_names_the_field(edit: str, replacement: str, message: str) -> None:
    with pytest.raises(ProfileError) as err:
        parse_profile(_broken(edit, replacement), "my-robot.toml")
    assert str(err.value).startswith("my-robot.toml: ")
    assert message in str(err.value)


def test_cli_reports_a_bad_profile_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(doc_example().replace("median_s = 0.30", 'median_s = "fast"'))
    assert main(["simulate", "--profile", str(bad), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "field 'inference.median_s' must be a number" in err and "Traceback" not in err
    garbage = tmp_path / "garbage.toml"
    garbage.write_bytes(b"name = [unterminated\n\xff")
    assert main(["simulate", "--profile", str(garbage), "--episodes", "1"]) == 2
    assert "garbage.toml" in capsys.readouterr().err
    assert main(["simulate", "--profile", "no-such-profile", "--episodes", "1"]) == 2
    assert "unknown profile 'no-such-profile'" in capsys.readouterr().err
    assert main(["simulate", "--profile", str(tmp_path / "missing.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["normal", "lognormal", "pareto"])
def test_distributions_have_the_stated_median(kind: str) -> None:
    import random

    dist = Distribution(kind, 0.5, {"normal": 0.1, "lognormal": 0.4, "pareto": 2.0}[kind])
    rng = random.Random(1)
    samples = [dist.sample(rng) for _ in range(20_000)]
    assert statistics.median(samples) == pytest.approx(0.5, rel=0.03)
    assert min(samples) >= 0.0


def test_profile_features_change_latency_as_documented() -> None:
    base = load_profile("navida-g1")
    quiet = base.for_episode(0, 0)
    few = statistics.mean(quiet.inference_s(frames=1, units=3, t=0.0) for _ in range(500))
    many = statistics.mean(quiet.inference_s(frames=5, units=3, t=0.0) for _ in range(500))
    assert many - few == pytest.approx(4 * base.per_frame_s, abs=0.02)
    drift = load_profile("drift").for_episode(0, 0)
    early = statistics.mean(drift.inference_s(frames=2, units=3, t=0.0) for _ in range(500))
    late = statistics.mean(drift.inference_s(frames=2, units=3, t=120.0) for _ in range(500))
    assert late - early == pytest.approx(1.0, abs=0.03)
    spiky = load_profile("spiky").for_episode(0, 0)
    draws = [spiky.inference_s(frames=1, units=4, t=0.0) for _ in range(2000)]
    assert 0.05 < sum(d > 1.4 for d in draws) / len(draws) < 0.11
    three = ActionUnit(Kind.FORWARD, 3)
    t = base.for_episode(0, 1)
    # Noise slows a run, never speeds it past its cap: the noiseless duration is the least,
    # and the mean lies above it (by about relative_noise / sqrt(2 pi) of the cruise).
    nominal = base.forward.overhead_s + 3 * base.forward.per_step_s
    drawn = [t.unit_s(three) for _ in range(500)]
    assert min(drawn) == pytest.approx(nominal)
    assert nominal < statistics.mean(drawn) < nominal * (1 + base.relative_noise)
    assert t.unit_s(FORWARD) > 0
