"""Deprecated import paths of modules that moved out of :mod:`scenes` (removed in 0.3)."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable
from typing import Any


def alias(old: str, new: str) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``old`` that warns (a DeprecationWarning, on each access;
    Python's filters show it once per call site) and returns ``new``'s attribute."""

    def __getattr__(name: str) -> Any:
        warnings.warn(f"{old} is deprecated; import from {new} instead.", DeprecationWarning,
                      stacklevel=2)
        return getattr(importlib.import_module(new), name)

    return __getattr__
