"""The docs' runnable examples run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_navigators_example_runs(capsys: pytest.CaptureFixture[str]) -> None:
    blocks = re.findall(r"```python\n(.*?)```", (DOCS / "navigators.md").read_text(), flags=re.S)
    assert blocks, "docs/navigators.md lost its example"
    exec(compile(blocks[0], "docs/navigators.md", "exec"), {"__name__": "__doc_example__"})
    assert "waiting per episode: blocking" in capsys.readouterr().out
