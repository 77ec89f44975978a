"""Range-checked argparse types: a numeric option outside its range is refused by argparse in
one line (``argument --fps: 1e+17 is out of range: ...``, exit 2) before any work starts, so
a typo cannot start an endless loop or a many-gigabyte allocation."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def int_range(lo: int, hi: int, fix: str = "") -> Callable[[str], int]:
    """An argparse ``type=`` accepting integers in ``lo..hi`` (both included)."""

    def parse(text: str) -> int:
        try:
            value = int(text.strip()) if len(text) <= 40 else None
        except ValueError:
            value = None
        if value is None:
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not an integer (allowed {lo}..{hi})")
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(
                f"{text!r} is out of range: allowed {lo}..{hi}{'; ' + fix if fix else ''}")
        return value

    parse.__name__ = "integer"  # argparse names the type in its own messages
    return parse


def float_range(lo: float, hi: float, *, lo_open: bool = False, fix: str = "") -> Callable[[str], float]:
    """An argparse ``type=`` accepting finite numbers in ``[lo, hi]`` (``(lo, hi]`` with
    ``lo_open``)."""
    span = f"{'more than ' if lo_open else ''}{lo:g}..{hi:g}"

    def parse(text: str) -> float:
        try:
            value = float(text) if len(text) <= 40 else math.nan
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not a finite number (allowed {span})")
        if value < lo or value > hi or (lo_open and value == lo):
            raise argparse.ArgumentTypeError(
                f"{text!r} is out of range: allowed {span}{'; ' + fix if fix else ''}")
        return value

    parse.__name__ = "number"
    return parse
