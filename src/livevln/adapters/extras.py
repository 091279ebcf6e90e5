"""Optional packages: a clear error naming the extra that installs one that is missing."""

from __future__ import annotations

import importlib.util

from livevln.core.errors import ConfigError

EXTRAS = {"PIL": "robot", "cyclonedds": "robot", "mujoco": "sim", "skfmm": "sim",
          "matplotlib": "report", "torch": "hf", "transformers": "hf", "ray": "ray",
          "fastapi": "serve", "starlette": "serve", "uvicorn": "serve",
          "mcap": "mcap", "prometheus_client": "metrics"}
"""Which extra of the package (``pip install '.[EXTRA]'``) brings each optional top-level module."""


def install_hint(extra: str) -> str:
    """The line that installs ``extra``: livevln is installed from a checkout (or its wheel)."""
    return f"pip install '.[{extra}]' in a livevln checkout"


def missing_extra(module: str, why: str) -> ConfigError:
    """The error for ``module`` missing: what needed it and the install line."""
    top = module.split(".")[0]
    extra = EXTRAS.get(top)
    hint = install_hint(extra) if extra else f"pip install {top}"
    return ConfigError(f"{why} needs the {top} package, which is not installed: {hint}")


def require(module: str, why: str) -> None:
    """Raise ``missing_extra`` unless ``module`` can be imported."""
    if importlib.util.find_spec(module) is None:
        raise missing_extra(module, why)
