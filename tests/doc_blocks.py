"""The fenced code blocks of README.md and docs/*.md, their markers, and the test's size rewrites.

Every block says in its fence's info string what it is; the first word stays the language, which
is all GitHub reads, so the block still renders as shell, Python or TOML:

    ```sh runnable                       run by tests/test_docs.py, every command must exit 0
    ```sh runnable server                a server: started, must print its ready line, then
                                         SIGINT, and it must exit 0
    ```sh runnable install               the robot install: run by its own test, in a temp venv
    ```toml runnable file=NAME           written to NAME in every working directory first
    ```python runnable                   run as a script
    ```sh not-runnable: REASON           never run; the reason is required
    ```text                              not code: a layout, formulas, a program's output

A runnable shell block holds one simple command per line (continued with a trailing backslash),
comments allowed, no pipes or `&&`.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

_FENCE = re.compile(r"^(\s*)(```+|~~~+)(.*)$")
SHELL = {"sh", "bash", "shell", "console"}
ATTRS = {"server", "install"}


@dataclass(frozen=True)
class Block:
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str
    kind: str  # "runnable", "not-runnable", "text", or "" (unmarked: an error)
    attrs: tuple[str, ...] = ()
    reason: str = ""
    body: str = ""
    problems: tuple[str, ...] = field(default=())

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    @property
    def file(self) -> str | None:
        """NAME of ``file=NAME``."""
        return next((a[5:] for a in self.attrs if a.startswith("file=")), None)


def _marker(lang: str, rest: str) -> tuple[str, tuple[str, ...], str, tuple[str, ...]]:
    """kind, attrs, reason and problems of a fence's info string after its language."""
    if not rest:
        return ("text", (), "", ()) if lang == "text" else ("", (), "", ())
    if rest.startswith("not-runnable"):
        reason = rest[len("not-runnable"):].lstrip(":").strip()
        return "not-runnable", (), reason, () if reason else ("not-runnable without a reason",)
    words = rest.split()
    if words[0] != "runnable":
        return "", (), "", (f"unknown marker {rest!r}",)
    attrs = tuple(words[1:])
    bad = [a for a in attrs if a not in ATTRS and not a.startswith("file=")]
    return "runnable", attrs, "", tuple(f"unknown attribute {a!r}" for a in bad)


def blocks(path: Path) -> list[Block]:
    """Every fenced block of one Markdown file, in order."""
    lines = path.read_text().splitlines()
    found: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, info = m.groups()
        end = i + 1
        while end < len(lines) and not re.match(rf"^\s*{re.escape(fence[0])}{{{len(fence)},}}\s*$",
                                                lines[end]):
            end += 1
        lang, _, rest = info.strip().partition(" ")
        kind, attrs, reason, problems = _marker(lang, rest.strip())
        if indent:
            problems += ("an indented fence",)
        if end == len(lines):
            problems += ("a fence never closed",)
        found.append(Block(path, i + 1, lang, kind, attrs, reason,
                           "\n".join(lines[i + 1:end]) + "\n", problems))
        i = end + 1
    return found


def all_blocks() -> list[Block]:
    return [b for path in DOCS for b in blocks(path)]


def commands(block: Block) -> list[list[str]]:
    """The commands of a shell block, one token list per logical line."""
    logical: list[str] = []
    pending = ""
    for raw in block.body.splitlines():
        if raw.endswith("\\"):
            pending += raw[:-1] + " "
            continue
        logical.append(pending + raw)
        pending = ""
    if pending:
        logical.append(pending)
    found = []
    for line in logical:
        tokens = shlex.split(line, comments=True)
        if not tokens:
            continue
        operators = [t for t in tokens if t in {"|", "||", "&&", ";", "&", ">", "<"}]
        if operators:
            raise ValueError(f"{block.where}: not a simple command: {line!r}")
        found.append(tokens)
    return found


# What the test changes in a command, and nothing else: sizes, so that the whole file runs in
# about two minutes on 2 cores, and ports, so that a server never takes one already in use.
#
#   command                        flag           in the test   when the command lacks the flag
#   ---------------------------    -------------  -----------   -------------------------------
SIZES: dict[str, list[tuple[str, str, bool]]] = {
    # (flag, value, add it when absent)
    "livevln bench":               [("--episodes", "2", True)],  # default: the whole split
    "livevln simulate":            [("--episodes", "2", True)],  # default: 40
    "livevln loopback":            [("--episodes", "1", True),   # real time: 1 episode
                                    ("--time-scale", "0.05", True)],  # x0.05 instead of x0.2
    "livevln fleet":               [("--robots", "1,2", True),   # default: 1..64
                                    ("--duration", "60", True),  # default: 300 s
                                    ("--seeds", "2", False)],
    "livevln episodes":            [("--scenes", "0-1", True),
                                    ("--per-scene", "1", True)],
    "livevln serve":               [("--port", "0", False)],     # 0: a free port
    "python -m livevln.adapters.robots.velocity_http": [("--port", "0", False)],
    # python benchmarks/*.py: --quick appended (benchmark_quick below)
}


def command_key(tokens: list[str]) -> str:
    if tokens[0] == "livevln" and len(tokens) > 1:
        return f"livevln {tokens[1]}"
    if tokens[:2] == ["python", "-m"] and len(tokens) > 2:
        return f"python -m {tokens[2]}"
    return tokens[0]


def set_flag(tokens: list[str], flag: str, value: str, add: bool) -> list[str]:
    out = list(tokens)
    for i, token in enumerate(out):
        if token == flag and i + 1 < len(out):
            out[i + 1] = value
            return out
        if token.startswith(flag + "="):
            out[i] = f"{flag}={value}"
            return out
    return [*out, flag, value] if add else out


def is_benchmark(tokens: list[str]) -> bool:
    return (tokens[0] == "python" and len(tokens) > 1 and tokens[1].startswith("benchmarks/")
            and tokens[1].endswith(".py"))


def rewrite(tokens: list[str], benchmark_has_quick: bool = True) -> list[str]:
    """The command as the test runs it: SIZES applied; a benchmark gets --quick (or, while its
    script has no --quick yet, --episodes 2)."""
    out = list(tokens)
    for flag, value, add in SIZES.get(command_key(tokens), []):
        out = set_flag(out, flag, value, add)
    if is_benchmark(tokens):
        out = [*out, "--quick"] if benchmark_has_quick else set_flag(out, "--episodes", "2", True)
    return out
