"""The locks cover pyproject.toml: every dependency of every extra is pinned, within its range."""

from __future__ import annotations

import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCKS = ROOT / "locks"
# The machines the locks are made for (`make lock`: --python-version 3.11, x86_64 Linux).
TARGET = {"python_version": "3.11", "python_full_version": "3.11.0", "sys_platform": "linux",
          "platform_system": "Linux", "platform_machine": "x86_64", "os_name": "posix",
          "implementation_name": "cpython", "platform_python_implementation": "CPython"}
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)")


def pins(text: str) -> dict[str, str]:
    """name -> exact version of every requirement a lock pins."""
    found = (_PIN.match(line) for line in text.splitlines())
    return {canonicalize_name(m.group(1)): m.group(2) for m in found if m}


def lock_extras(text: str) -> set[str]:
    """The extras a lock was compiled for, read from the command uv writes into its header."""
    command = next((line for line in text.splitlines()[:5] if "uv pip compile" in line), None)
    assert command is not None, "a lock without uv's header: make it with `make lock`"
    return set(re.findall(r"--extra[ =](\S+)", command))


def required(pyproject: dict[str, object], extras: set[str]) -> list[Requirement]:
    """What installing the project with ``extras`` asks for on the target, build backend too."""
    project = pyproject["project"]
    build = pyproject["build-system"]
    assert isinstance(project, dict) and isinstance(build, dict)
    names = list(project["dependencies"]) + list(build["requires"])
    for extra in sorted(extras):
        names += project["optional-dependencies"][extra]
    reqs = [Requirement(name) for name in names]
    return [r for r in reqs if r.marker is None or r.marker.evaluate(TARGET)]


def uncovered(pyproject: dict[str, object], lock_text: str) -> list[str]:
    """The requirements of the lock's extras that it does not pin within their range."""
    pinned = pins(lock_text)
    missing = []
    for req in required(pyproject, lock_extras(lock_text)):
        version = pinned.get(canonicalize_name(req.name))
        if version is None:
            missing.append(f"{req} is not in the lock")
        elif not req.specifier.contains(Version(version), prereleases=True):
            missing.append(f"{req} is locked at {version}, outside its range")
    return missing


def load_pyproject(text: str | None = None) -> dict[str, object]:
    return tomllib.loads(text if text is not None else (ROOT / "pyproject.toml").read_text())


LOCK_FILES = sorted(LOCKS.glob("*.txt"))


def test_the_makefile_installs_a_lock_for_each_venv() -> None:
    names = {p.name for p in LOCK_FILES}
    assert names == {"full.txt", "demo.txt", "robot.txt", "ros2.txt"}
    makefile = (ROOT / "Makefile").read_text()
    call = r"\$\(call locked,\$\([A-Z0-9_]+\),locks/([a-z0-9]+\.txt)\)"
    installed = set(re.findall(call, makefile))
    assert installed == names


@pytest.mark.parametrize("lock", LOCK_FILES, ids=lambda p: p.name)
def test_every_dependency_of_a_locked_extra_is_pinned_in_range(lock: Path) -> None:
    text = lock.read_text()
    assert uncovered(load_pyproject(), text) == []
    # Hash-checked: pip refuses a changed file, and installs nothing the lock does not name.
    blocks = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 2)[2])
    assert all("--hash=sha256:" in b for b in blocks if _PIN.match(b)), "a pin without a hash"


def test_every_extra_is_in_the_full_lock() -> None:
    extras = set(load_pyproject()["project"]["optional-dependencies"])  # type: ignore[index]
    assert extras - {"ros2"} == lock_extras((LOCKS / "full.txt").read_text())
    assert "ros2" in lock_extras((LOCKS / "ros2.txt").read_text())


def test_an_unlocked_dependency_is_caught() -> None:
    """The check above finds a new dependency, a new extra's, and a range the pin left."""
    text = (ROOT / "pyproject.toml").read_text()
    full = (LOCKS / "full.txt").read_text()
    added = text.replace('"msgpack>=1.0",', '"msgpack>=1.0",\n    "crcmod>=1.7",', 1)
    assert uncovered(load_pyproject(added), full) == ["crcmod>=1.7 is not in the lock"]
    raised = text.replace('"msgpack>=1.0"', '"msgpack>=99"', 1)
    assert uncovered(load_pyproject(raised), full)[0].startswith("msgpack>=99 is locked at")
    extra = text.replace('"Pillow>=10.0",\n    "cyclonedds', '"Pillow>=10.0",\n    "pyserial>=3.5",'
                         '\n    "cyclonedds', 1)
    assert uncovered(load_pyproject(extra), full) == ["pyserial>=3.5 is not in the lock"]


def test_the_full_venv_is_the_full_lock() -> None:
    """Under `make test` the interpreter is .venv, installed from locks/full.txt alone."""
    if Path(sys.prefix).resolve() != (ROOT / ".venv").resolve():
        pytest.skip("not running in the project's .venv")
    off = []
    for name, version in pins((LOCKS / "full.txt").read_text()).items():
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            installed = "absent"
        if installed != version:
            off.append(f"{name}: locked {version}, installed {installed}")
    assert off == []
