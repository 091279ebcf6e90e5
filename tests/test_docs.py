"""The docs' code blocks run as written.

Every fenced block of README.md and docs/*.md is marked in its info string (``sh runnable``,
``sh not-runnable: REASON``, ``text``, ...; tests/doc_blocks.py lists the markers). The runnable
ones run here, each in a fresh temporary working directory with PATH led by the project's
.venv/bin (as with ``source .venv/bin/activate``), so that nothing they write lands in the
checkout. Only sizes and ports change (``doc_blocks.SIZES``), and ``python benchmarks/*.py``
gets ``--quick``. The documented robot install runs in a temporary venv, from PyPI.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import subprocess
import threading
import time
from collections import Counter
from functools import cache
from pathlib import Path

import pytest
from doc_blocks import ROOT, Block, all_blocks, commands, is_benchmark, rewrite

DOCS = ROOT / "docs"
VENV_BIN = ROOT / ".venv" / "bin"
HEAVY = ("mujoco", "skfmm", "matplotlib", "torch", "transformers", "scipy")
READY = re.compile(r"\b(listening on|serving|ready)\b")
BLOCKS = all_blocks()
RUNNABLE = [b for b in BLOCKS if b.kind == "runnable" and "install" not in b.attrs
            and b.file is None]


def test_navigators_example_runs(capsys: pytest.CaptureFixture[str]) -> None:
    blocks = re.findall(r"```python runnable\n(.*?)```", (DOCS / "navigators.md").read_text(),
                        flags=re.S)
    assert blocks, "docs/navigators.md lost its example"
    exec(compile(blocks[0], "docs/navigators.md", "exec"), {"__name__": "__doc_example__"})
    assert "waiting per episode: blocking" in capsys.readouterr().out


def test_every_block_is_marked() -> None:
    problems = [f"{b.where}: {p}" for b in BLOCKS for p in b.problems]
    problems += [f"{b.where}: unmarked ```{b.lang} block: add `runnable`, "
                 "`not-runnable: REASON`, or make it ```text (tests/doc_blocks.py)"
                 for b in BLOCKS if not b.kind]
    problems += [f"{b.where}: `runnable` on a {b.lang or 'plain'} block: only sh, python and "
                 "toml (with file=NAME) run" for b in BLOCKS if b.kind == "runnable"
                 and not (b.lang in {"sh", "python"} or (b.lang == "toml" and b.file))]
    installs = [b for b in BLOCKS if "install" in b.attrs]
    if len(installs) != 1:
        problems.append(f"one `runnable install` block expected, found {len(installs)}")
    for b in BLOCKS:
        if b.lang == "sh" and b.kind == "runnable":
            try:
                commands(b)
            except ValueError as error:
                problems.append(str(error))
    counts = Counter(b.kind for b in BLOCKS)
    reasons = Counter(b.reason for b in BLOCKS if b.kind == "not-runnable")
    print(f"\n{len(BLOCKS)} blocks: {counts['runnable']} runnable, "
          f"{counts['not-runnable']} not runnable, {counts['text']} text")
    for reason, n in sorted(reasons.items()):
        print(f"  not runnable x{n}: {reason}")
    assert not problems, "\n".join(problems)


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "PYTHONHOME"}}
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(VENV_BIN.parent)
    env["MPLBACKEND"] = "Agg"
    env["COLUMNS"] = "160"
    return env


@cache
def _has_quick(script: str) -> bool:
    """Whether benchmarks/SCRIPT takes --quick (until every script does: --episodes 2)."""
    done = subprocess.run([str(VENV_BIN / "python"), str(ROOT / script), "--help"],
                          capture_output=True, text=True, timeout=60)
    return "--quick" in done.stdout


def _prepare(workdir: Path) -> None:
    """What the docs say to create first (``file=NAME`` blocks), and benchmarks/ for the
    benchmark commands, which name their script relative to the checkout."""
    for b in BLOCKS:
        if b.kind == "runnable" and b.file:
            (workdir / b.file).write_text(b.body)
    (workdir / "benchmarks").symlink_to(ROOT / "benchmarks")


def _as_run(tokens: list[str]) -> list[str]:
    quick = _has_quick(tokens[1]) if is_benchmark(tokens) else True
    return rewrite(tokens, benchmark_has_quick=quick)


def _run_server(block: Block, tokens: list[str], workdir: Path) -> None:
    proc = subprocess.Popen(tokens, cwd=workdir, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: queue.Queue[str] = queue.Queue()
    seen: list[str] = []
    assert proc.stdout is not None
    out = proc.stdout

    def pump() -> None:
        for line in out:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    try:
        deadline = time.monotonic() + 90
        while not any(READY.search(line) for line in seen):
            try:
                seen.append(lines.get(timeout=max(0.1, deadline - time.monotonic())))
            except queue.Empty:
                pytest.fail(f"{block.where}: {' '.join(tokens)} printed no ready line in 90 s:\n"
                            + "".join(seen))
        time.sleep(1.0)
        assert proc.poll() is None, f"{block.where}: the server exited:\n" + "".join(seen)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=20)
        assert code == 0, f"{block.where}: exit {code} on SIGINT:\n" + "".join(seen)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.parametrize("block", RUNNABLE, ids=[b.where for b in RUNNABLE])
def test_runnable_block_runs(block: Block, tmp_path: Path) -> None:
    _prepare(tmp_path)
    if block.lang == "python":
        script = tmp_path / "block.py"
        script.write_text(block.body)
        done = subprocess.run([str(VENV_BIN / "python"), str(script)], cwd=tmp_path, env=_env(),
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, f"{block.where}:\n{done.stdout}\n{done.stderr}"
        return
    for written in commands(block):
        tokens = _as_run(written)
        found = shutil.which(tokens[0], path=_env()["PATH"])
        assert found, f"{block.where}: {tokens[0]} is not on PATH"
        if "server" in block.attrs:
            _run_server(block, [found, *tokens[1:]], tmp_path)
            continue
        done = subprocess.run([found, *tokens[1:]], cwd=tmp_path, env=_env(),
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, (f"{block.where}: exit {done.returncode}: "
                                      f"{' '.join(tokens)}\n{done.stdout[-3000:]}\n"
                                      f"{done.stderr[-3000:]}")


def _copy_checkout(to: Path) -> None:
    """The checkout's files (tracked, and untracked but not ignored), without .git or venvs."""
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout
    for name in filter(None, listed.split("\0")):
        source = ROOT / name
        if source.is_file():
            (to / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, to / name)


def test_robot_install_as_documented(tmp_path: Path) -> None:
    """The documented unlocked robot install, as written but for the venv's path, from a copy of
    the checkout (pip builds the package where it runs): then `livevln run --help` works from
    that venv, and nothing of the simulator, the report or the ML stack came with it."""
    (block,) = [b for b in BLOCKS if "install" in b.attrs]
    checkout = tmp_path / "checkout"
    _copy_checkout(checkout)
    venv = tmp_path / "robot-venv"
    env = {k: v for k, v in os.environ.items()
           if k not in {"PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV"}}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if Path(p).resolve() != VENV_BIN.resolve())
    written = commands(block)
    assert any("pip" in Path(c[0]).name and "install" in c and ".[robot]" in c for c in written), \
        f"{block.where}: no `pip install '.[robot]'` in the install block"
    for tokens in written:
        tokens = [str(venv) + t[len(".venv-robot"):]
                  if t == ".venv-robot" or t.startswith(".venv-robot/") else t for t in tokens]
        done = subprocess.run(tokens, cwd=checkout, env=env, capture_output=True, text=True,
                              timeout=600)
        assert done.returncode == 0, f"{block.where}: {tokens}\n{done.stdout}\n{done.stderr}"
    done = subprocess.run([str(venv / "bin" / "livevln"), "run", "--help"], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "--robot" in done.stdout, done.stderr
    check = ("import importlib.util, sys; "
             f"print(' '.join(m for m in {HEAVY!r} if importlib.util.find_spec(m)))")
    done = subprocess.run([str(venv / "bin" / "python"), "-c", check], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.split() == [], f"the robot install brought {done.stdout.strip()}"
