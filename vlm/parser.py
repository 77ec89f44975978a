"""Parse a VLM answer into N waypoints, or say precisely why it cannot be used.

The model may wrap its JSON in a Markdown fence, put prose around it, answer a bare
list or an object. :func:`parse_waypoints` never raises on model output: it returns a
:class:`ParseResult` with status ``ok`` and an (n, 2) array, or status ``invalid`` and a
reason from :data:`REASONS`.

JSON is located with ``json.JSONDecoder.raw_decode`` at each ``{`` / ``[`` (the standard
library has no "find JSON inside text" function); fenced blocks are tried first.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from scenes.trajectory import resample_polyline

#: Why an answer is invalid.
REASONS: tuple[str, ...] = (
    "no_json",        # no JSON value anywhere in the text
    "bad_json",       # something JSON-like that does not decode
    "bad_shape",      # JSON, but not a list of [x, y] / {"x", "y"} points
    "wrong_count",    # not exactly n points (strict mode), or < 2 points (lenient)
    "non_finite",     # NaN / Infinity / overflowing numbers
    "out_of_bounds",  # a point outside the image
    "empty",          # empty or whitespace-only text
)
_LIST_KEYS = ("waypoints", "path", "trajectory", "points")
_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)
_DECISIONS = ("keep", "shift", "reroute")
#: Decode attempts per text source; bounds the work on adversarial text (each failed
#: attempt at a '[' or '{' costs a scan).
MAX_DECODE_ATTEMPTS = 256


@dataclass(frozen=True)
class ParseResult:
    """The outcome of parsing one answer.

    Attributes:
        status: "ok" or "invalid".
        reason: one of :data:`REASONS` when invalid, else None.
        detail: a short human-readable explanation (the bad value, the count...).
        xy: (n, 2) float64 in the answer's coordinate convention, or None.
        decision: "keep" / "shift" / "reroute" when the answer states one, else None.
        explanation: the answer's explanation string, if any.
        mode: "strict", or "resampled" when lenient mode resampled to n points.
        n_found: number of points in the answer (None when none could be read).
    """

    status: Literal["ok", "invalid"]
    reason: str | None
    detail: str | None
    xy: NDArray[np.float64] | None
    decision: str | None = None
    explanation: str | None = None
    mode: str = "strict"
    n_found: int | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _invalid(reason: str, detail: str, **kw: Any) -> ParseResult:
    return ParseResult("invalid", reason, detail, None, **kw)


def _candidates(text: str) -> tuple[list[Any], bool, bool]:
    """Decoded JSON values in the text (fenced blocks first), whether any '{'/'[' was seen,
    and whether the first bracket failed to decode (truncated or broken JSON)."""
    decoder = json.JSONDecoder()
    found: list[Any] = []
    sources = [m.group(1) for m in _FENCE.finditer(text)] + [text]
    saw_bracket = False
    first_failed: bool | None = None
    for src in sources:
        i = 0
        attempts = 0
        while i < len(src) and attempts < MAX_DECODE_ATTEMPTS:
            attempts += 1
            j_obj, j_arr = src.find("{", i), src.find("[", i)
            starts = [j for j in (j_obj, j_arr) if j >= 0]
            if not starts:
                break
            j = min(starts)
            saw_bracket = True
            try:
                value, end = decoder.raw_decode(src, j)
            except (json.JSONDecodeError, RecursionError, ValueError):
                if first_failed is None:
                    first_failed = True
                i = j + 1
                continue
            if first_failed is None:
                first_failed = False
            found.append(value)
            i = end
    return found, saw_bracket, bool(first_failed)


def _point(p: Any) -> tuple[float, float] | None:
    """One [x, y] / (x, y) / {"x": .., "y": ..} point as floats, or None."""
    if isinstance(p, dict):
        keys = {str(k).lower(): v for k, v in p.items()}
        if "x" not in keys or "y" not in keys:
            return None
        p = [keys["x"], keys["y"]]
    if not isinstance(p, (list, tuple)) or len(p) != 2:
        return None
    out = []
    for v in p:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return None
        try:
            out.append(float(v))
        except OverflowError:  # huge ints
            out.append(math.inf)
    return out[0], out[1]


def _points_of(value: Any) -> tuple[list[tuple[float, float]] | None, dict[str, Any]]:
    """Waypoints and the enclosing object (for decision/explanation) of a JSON value."""
    obj: dict[str, Any] = {}
    if isinstance(value, dict):
        obj = value
        lst = next((value[k] for k in _LIST_KEYS if k in value), None)
        if lst is None:  # maybe keys differ only in case
            lower = {str(k).lower(): v for k, v in value.items()}
            lst = next((lower[k] for k in _LIST_KEYS if k in lower), None)
        value = lst
    if not isinstance(value, list) or not value:
        return None, obj
    pts = [_point(p) for p in value]
    if any(p is None for p in pts):
        return None, obj
    return pts, obj  # type: ignore[return-value]


def _decision(obj: dict[str, Any]) -> str | None:
    d = obj.get("decision")
    if isinstance(d, str) and d.strip().lower() in _DECISIONS:
        return d.strip().lower()
    return None


def parse_waypoints(text: Any, *, n: int = 16, width: float, height: float,
                    lenient: bool = False) -> ParseResult:
    """Parse an answer into exactly ``n`` waypoints inside ``[0, width] x [0, height]``.

    Args:
        text: the raw model answer (anything; non-strings are invalid, never an error).
        n: the number of waypoints required.
        width, height: the closed coordinate box of the answer convention (resized
            input size for ``input_px``, Image 1 size for ``image1_px``, 1000 x 1000
            for ``norm1000``; see :func:`vlm.geometry.answer_bounds`).
        lenient: accept any count >= 2 and resample to ``n`` by arc length (recorded as
            ``mode="resampled"``).

    Returns:
        ParseResult; ``xy`` is (n, 2) float64 in the answer convention when ok.
    """
    try:
        return _parse(text, n=n, width=float(width), height=float(height), lenient=lenient)
    except RecursionError:  # pathologically nested input
        return _invalid("bad_json", "nesting too deep")


def _parse(text: Any, *, n: int, width: float, height: float, lenient: bool) -> ParseResult:
    if not isinstance(text, str):
        return _invalid("no_json", f"answer is {type(text).__name__}, not text")
    if not text.strip():
        return _invalid("empty", "empty answer")
    values, saw_bracket, first_failed = _candidates(text)
    if not values:
        if saw_bracket:
            return _invalid("bad_json", "JSON-like text that does not decode")
        return _invalid("no_json", "no JSON object or list in the answer")
    pts: list[tuple[float, float]] | None = None
    obj: dict[str, Any] = {}
    for value in values:
        pts, obj = _points_of(value)
        if pts is not None:
            break
    if pts is None:
        if first_failed:
            return _invalid("bad_json", "the outermost JSON does not decode (truncated answer?)",
                            decision=_decision(obj))
        return _invalid("bad_shape", "JSON found but no list of [x, y] or {\"x\", \"y\"} points",
                        decision=_decision(obj))
    decision = _decision(obj)
    expl = obj.get("explanation")
    explanation = expl if isinstance(expl, str) else None
    arr = np.asarray(pts, dtype=np.float64)
    count = len(arr)
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        return _invalid("non_finite", f"point {bad} is {arr[bad].tolist()}", decision=decision,
                        explanation=explanation, n_found=count)
    inside = (arr[:, 0] >= 0) & (arr[:, 0] <= width) & (arr[:, 1] >= 0) & (arr[:, 1] <= height)
    if not inside.all():
        bad = int(np.flatnonzero(~inside)[0])
        return _invalid("out_of_bounds", f"point {bad} {arr[bad].tolist()} outside "
                        f"[0, {width:g}] x [0, {height:g}]", decision=decision,
                        explanation=explanation, n_found=count)
    mode = "strict"
    if count != n:
        if not lenient or count < 2:
            return _invalid("wrong_count", f"{count} points, expected {n}", decision=decision,
                            explanation=explanation, n_found=count)
        arr = resample_polyline(arr, n)
        mode = "resampled"
    arr.setflags(write=False)
    return ParseResult("ok", None, None, arr, decision, explanation, mode, count)
