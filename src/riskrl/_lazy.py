"""Lazy re-exports: a package's public names load their module on first access.

This keeps ``import riskrl`` light (no torch, no mujoco) while ``from riskrl.agents import
RAUCB`` still works, and lets each concept live in its own module.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, table: dict[str, str]) -> tuple[Callable[[str], Any], Callable]:
    """Return ``(__getattr__, __dir__)`` for a package whose names live in submodules.

    ``table`` maps a public name to the submodule (relative, e.g. ``"._ra_ucb"``) defining it.
    """

    def __getattr__(name: str) -> Any:
        if name not in table:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module = importlib.import_module(table[name], package)
        return getattr(module, name)

    def __dir__() -> list[str]:  # the lazy names and the module's own (ENV_IDS, ...)
        import sys

        return sorted(set(table) | set(vars(sys.modules[package])))

    return __getattr__, __dir__
