"""``--config FILE`` and ``--print-config``: the file's values are the command's options, the
command line overrides them, bad keys and values are one line naming the key and the file, and
what ``--print-config`` prints reads back to the same options."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from livevln.cli.config import CONFIG_COMMANDS, apply_config, settle_appends
from livevln.cli.main import build_parser, main

# Each command with options that are not its defaults, of every kind: flags, lists, numbers,
# paths, a repeatable option, an optional value.
NON_DEFAULT = {
    "run": ["--server", "ws://127.0.0.1:9", "--robot", "http", "--robot-url",
            "http://127.0.0.1:8080", "--instruction", 'stop at "the" door',
            "--instruction", "walk on", "--runtimes", "livevln,blocking", "--time-scale", "0.25",
            "--quiet", "--ros2-stamped", "--out", "some/where"],
    "serve": ["--host", "0.0.0.0", "--port", "0", "--profile", "navida-g1", "--workers", "2",
              "--max-batch", "4", "--batch-window-ms", "2.5", "--token-file", "tok"],
    "bench": ["--runtimes", "livevln", "--profile", "navida-g1", "--episodes", "2", "--ray",
              "--noise-scale", "0", "--blend-turns", "--format", "json"],
    "simulate": ["--profile", "navida-g1,streamvln-g1", "--episodes", "5", "--seed", "7",
                 "--lengths", "r2r", "--motion", "continuous"],
    "fleet": ["--robots", "1,4,2", "--duration", "60", "--eta-limit", "0.1", "--no-refine",
              "--policy", "deadline"],
}


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = build_parser()
    from_file = apply_config(parser, argv)
    args = parser.parse_args(argv)
    settle_appends(parser, args, from_file)
    return args


def _options(args: argparse.Namespace) -> dict[str, object]:
    return {k: v for k, v in vars(args).items() if k not in ("config", "print_config")}


def _printed(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 0
    return capsys.readouterr().out


def test_every_config_command_is_covered() -> None:
    assert set(NON_DEFAULT) == set(CONFIG_COMMANDS)


@pytest.mark.parametrize("command", CONFIG_COMMANDS)
def test_print_config_reads_back_to_the_same_options(command: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    argv = [command, *NON_DEFAULT[command]]
    text = _printed([*argv, "--print-config"], capsys)
    path = tmp_path / "config.toml"
    path.write_text(text)
    direct, via_file = _parse(argv), _parse([command, "--config", str(path)])
    assert _options(via_file) == _options(direct)
    assert _options(direct) != _options(_parse([command, "--server", "ws://h:1"]
                                                if command == "run" else [command]))
    # and printing the file's configuration prints the same file
    assert _printed([command, "--config", str(path), "--print-config"], capsys) == text


def test_keys_take_dashes_or_underscores_and_the_command_line_wins(tmp_path: Path) -> None:
    path = tmp_path / "sim.toml"
    path.write_text('episodes = 9\nseed = 3\nblend_turns = true\nruntimes = ["livevln", '
                    '"blocking"]\n')
    args = _parse(["simulate", "--config", str(path), "--seed", "5"])
    assert (args.episodes, args.seed, args.blend_turns) == (9, 5, True)
    assert args.runtimes == ("livevln", "blocking")
    assert _parse(["simulate", "--config", str(path), "--runtimes", "blocking"]).runtimes == (
        "blocking",)


def test_a_required_option_may_come_from_the_file_and_a_repeated_one_is_replaced(
        tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('server = "ws://gpu:8765"\nrobot = "http"\ninstruction = ["a", "b"]\n')
    args = _parse(["run", "--config", str(path)])
    assert (args.server, args.instruction) == ("ws://gpu:8765", ["a", "b"])
    assert _parse(["run", "--config", str(path), "--instruction", "c"]).instruction == ["c"]
    with pytest.raises(SystemExit):  # without the file, --server is still required
        _parse(["run", "--robot", "http"])


@pytest.mark.parametrize(("text", "message"), [
    ("episode = 3\n", "key 'episode': not an option of `livevln simulate`; did you mean "
                      "'episodes'?"),
    ('episodes = "many"\n', "key 'episodes': expected a whole number, got 'many'"),
    ("episodes = 0\n", "key 'episodes': expected a number >= 1, got 0"),
    ("blend-turns = 1\n", "key 'blend-turns': expected true or false, got a number"),
    ("seed = true\n", "key 'seed': expected a value (a string or a number), got true/false"),
    ('motion = "sideways"\n', "key 'motion': invalid choice: 'sideways'"),
    ('runtimes = "livevln,nope"\n', "key 'runtimes': unknown runtime(s) nope"),
    ("[simulate]\nepisodes = 3\n", "key 'simulate': a table, but the file is flat"),
    ('profile = "a"\nprofiles = "b"\n', "key 'profiles': sets the same option as key "
                                        "'profile'"),
    ("episodes = = 3\n", "not valid TOML"),
    ('token = "secret"\n', "key 'token': the token is not read from files"),
    ("config = 'other.toml'\n", "key 'config': not an option"),
])
def test_a_bad_file_is_one_line_naming_the_key_and_the_file(
        text: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["simulate", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"livevln: error: --config {path}: ")
    assert message in err


def test_a_missing_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fleet", "--config", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot read it" in err and "none.toml" in err


def test_a_run_from_a_file_records_what_the_file_held(tmp_path: Path) -> None:
    path = tmp_path / "bench.toml"
    path.write_text('runtimes = "livevln"\nprofile = "navida-g1"\nepisodes = 1\n'
                    f'out = "{tmp_path / "out"}"\nformat = "json"\n')
    assert main(["bench", "--config", str(path)]) == 0
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["command"] == (f"livevln bench --config {path}  # {path}: runtimes = "
                                   f'"livevln", profile = "navida-g1", episodes = 1, out = '
                                   f'"{tmp_path / "out"}", format = "json"')
    assert manifest["config"]["episodes"] == 1
    assert manifest["config"]["runtimes"] == ["livevln", "floor"]  # the floor is added


def test_the_token_is_never_printed(capsys: pytest.CaptureFixture[str]) -> None:
    text = _printed(["serve", "--token", "s3cret-value", "--print-config"], capsys)
    assert "s3cret-value" not in text and "token-file or $LIVEVLN_TOKEN" in text


def test_a_command_runs_from_its_file_as_from_its_flags(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    flags = ["--episodes", "3", "--runtimes", "livevln,blocking", "--seed", "4",
             "--format", "json"]
    assert main(["simulate", *flags]) == 0
    direct = json.loads(capsys.readouterr().out)
    path = tmp_path / "sim.toml"
    path.write_text('episodes = 3\nruntimes = ["livevln", "blocking"]\nseed = 4\n'
                    'format = "json"\n')
    assert main(["simulate", "--config", str(path)]) == 0
    assert json.loads(capsys.readouterr().out) == direct
