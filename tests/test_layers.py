"""Layering: the core imports nothing above it, and the robot side needs no heavy packages."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "livevln"
ABOVE_CORE = ("ports", "drivers", "adapters", "deploy", "eval", "cli", "world")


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


def test_drivers_and_ports_do_not_import_adapters_or_above() -> None:
    for folder in ("drivers", "ports"):
        for path in (SRC / folder).glob("*.py"):
            for name in _imports(path):
                assert not name.startswith(("livevln.adapters", "livevln.deploy", "livevln.eval",
                                            "livevln.cli")), f"{folder}/{path.name}: {name}"


def test_adapters_import_nothing_above_them() -> None:
    """Not even lazily: what an adapter needs from above is registered from there (the world's
    oracle, ``eval.served``)."""
    for path in (SRC / "adapters").rglob("*.py"):
        for name in _imports(path):
            assert not name.startswith(("livevln.deploy", "livevln.eval", "livevln.cli")), (
                f"{path.relative_to(SRC)}: {name}")


def test_deploy_imports_neither_eval_nor_world() -> None:
    """A real robot's path is core -> drivers -> adapters -> deploy: no import of eval, the
    world or the CLI anywhere in deploy, lazy ones included."""
    for path in (SRC / "deploy").glob("*.py"):
        for name in _imports(path):
            assert not name.startswith(("livevln.eval", "livevln.world", "livevln.cli")), (
                f"deploy/{path.name}: {name}")


def test_files_imports_only_the_core_errors() -> None:
    for path in (SRC / "files").glob("*.py"):
        for name in _imports(path):
            if name.startswith("livevln."):
                assert name == "livevln.core.errors", f"files/{path.name}: {name}"
            else:
                assert name.split(".")[0] in sys.stdlib_module_names, f"files/{path.name}: {name}"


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
                assert name.startswith(("livevln.core", "livevln.world", "livevln.files")), (
                    f"{path.name}: {name}")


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


def test_deploy_imports_without_eval_world_or_heavy_packages() -> None:
    """Every deploy module, imported in a fresh interpreter, loads nothing of eval or the world
    and no simulator, plotting or ML package (the [robot] install has none of them)."""
    modules = ", ".join(f"livevln.deploy.{p.stem}" for p in sorted((SRC / "deploy").glob("*.py"))
                        if p.stem != "__init__")
    code = (f"import sys; import {modules}; "
            "print(sorted(n for n in sys.modules if n.startswith(('livevln.eval', "
            "'livevln.world', 'livevln.cli')) or n.split('.')[0] in {'mujoco', 'skfmm', "
            "'matplotlib', 'torch', 'transformers', 'ray'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_serve_and_its_scale_out_import_without_ray_or_fastapi() -> None:
    """``serve --ray-serve`` imports ray, fastapi and starlette only when it deploys."""
    modules = ("livevln.cli.main, livevln.cli.deploy, livevln.adapters.transport.server, "
               "livevln.adapters.transport.ray_serve")
    assert _heavy_imported(modules, {"ray", "fastapi", "starlette", "uvicorn"}) == []


def test_learn_sits_under_the_cli_only() -> None:
    """``livevln.learn`` (training the learned navigator) may import eval, the world and the
    adapters; only the CLI may import it, and it imports neither the CLI nor deploy."""
    for path in (SRC / "learn").rglob("*.py"):
        for name in _imports(path):
            assert not name.startswith(("livevln.cli", "livevln.deploy")), (
                f"{path.relative_to(SRC)}: {name}")
    for path in SRC.rglob("*.py"):
        if path.parts[len(SRC.parts)] in ("learn", "cli"):
            continue
        for name in _imports(path):
            assert not name.startswith("livevln.learn"), f"{path.relative_to(SRC)}: {name}"


def test_learned_navigator_imports_without_torch() -> None:
    """torch is loaded when a checkpoint is, not when the adapter is imported."""
    heavy = {"torch", "mujoco", "skfmm"}
    assert _heavy_imported("livevln.adapters.navigators.learned", heavy) == []
