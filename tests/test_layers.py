"""Layering: the core imports nothing above it, and the robot side needs no heavy packages."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "livevln"
ABOVE_CORE = ("ports", "drivers", "adapters", "experiments", "cli", "world")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_core_imports_only_the_standard_library_and_itself() -> None:
    for path in (SRC / "core").rglob("*.py"):
        for name in _imports(path):
            if name.startswith("livevln."):
                assert name.startswith("livevln.core"), f"{path.name} imports {name}"
            else:
                assert name.split(".")[0] in sys.stdlib_module_names, f"{path.name}: {name}"


def test_drivers_and_ports_do_not_import_adapters_or_experiments() -> None:
    for folder in ("drivers", "ports"):
        for path in (SRC / folder).glob("*.py"):
            for name in _imports(path):
                assert not name.startswith(("livevln.adapters", "livevln.experiments",
                                            "livevln.cli")), f"{folder}/{path.name}: {name}"


def test_every_module_says_what_it_is_for() -> None:
    for path in SRC.rglob("*.py"):
        doc = ast.get_docstring(ast.parse(path.read_text()))
        assert doc, f"{path.relative_to(SRC)} has no module docstring"


def test_robot_side_imports_without_heavy_packages() -> None:
    code = (
        "import sys; import livevln.core, livevln.ports, livevln.drivers; "
        "heavy = {'mujoco', 'matplotlib', 'torch', 'transformers', 'numpy', 'rich'}; "
        "print(sorted(heavy & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_world_imports_only_the_core_and_itself() -> None:
    for path in (SRC / "world").glob("*.py"):
        for name in _imports(path):
            if name.startswith("livevln."):
                assert name.startswith(("livevln.core", "livevln.world")), f"{path.name}: {name}"


def _heavy_imported(modules: str, heavy: set[str]) -> list[str]:
    """The packages of ``heavy`` that importing ``modules`` (comma-separated) loads, in a
    fresh interpreter."""
    code = (f"import sys; import {modules}; "
            f"print(sorted(set({sorted(heavy)!r}) & {{n.split('.')[0] for n in sys.modules}}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return list(ast.literal_eval(out.stdout.strip()))


def test_robot_client_imports_without_sim_report_or_ml_packages() -> None:
    modules = ("livevln.drivers.realtime, livevln.adapters.navigators.remote, "
               "livevln.adapters.robots.http, livevln.adapters.robots.timed")
    heavy = {"mujoco", "matplotlib", "torch", "transformers", "skfmm"}
    assert _heavy_imported(modules, heavy) == []


def test_serve_and_its_scale_out_import_without_ray_or_fastapi() -> None:
    """``serve --ray-serve`` imports ray, fastapi and starlette only when it deploys."""
    modules = ("livevln.cli.main, livevln.cli.deploy, livevln.adapters.transport.server, "
               "livevln.adapters.transport.ray_serve")
    assert _heavy_imported(modules, {"ray", "fastapi", "starlette", "uvicorn"}) == []
