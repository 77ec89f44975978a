"""The `Trajectory`: an immutable ordered path in one frame's pixel coordinates."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scenes.errors import DataFormatError


def as_points(xy: ArrayLike, *, name: str = "points", min_points: int = 1) -> NDArray[np.float64]:
    """Validate and return an (N, 2) float64 array of finite points."""
    try:
        arr = np.array(xy, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataFormatError(f"{name} must be numbers [[x, y], ...], got {xy!r:.80}.") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise DataFormatError(f"{name} must have shape (N, 2), got {arr.shape}.")
    if len(arr) < min_points:
        raise DataFormatError(f"{name} needs at least {min_points} points, got {len(arr)}.")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise DataFormatError(f"{name} point {bad} is not finite: {arr[bad].tolist()}.")
    return arr


def cumulative_arclength(xy_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N,) cumulative arc length in pixels along an (N, 2) polyline, starting at 0."""
    seg = np.hypot(*np.diff(xy_px, axis=0).T) if len(xy_px) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_polyline(xy_px: ArrayLike, m: int) -> NDArray[np.float64]:
    """Resample an (N, 2) polyline to ``m`` points equally spaced in arc length.

    Both endpoints are kept exactly. A degenerate path (zero length) yields ``m``
    copies of its first point. Returns (m, 2) float64.
    """
    xy = np.asarray(xy_px, dtype=np.float64)
    if m < 2:
        raise ValueError(f"resampling needs m >= 2, got {m}")
    s = cumulative_arclength(xy)
    total = s[-1]
    if total <= 0.0:
        return np.repeat(xy[:1], m, axis=0)
    targets = np.linspace(0.0, total, m)
    # np.interp needs strictly increasing abscissae: drop repeated points.
    keep = np.concatenate([[True], np.diff(s) > 0])
    out = np.column_stack([np.interp(targets, s[keep], xy[keep, 0]),
                           np.interp(targets, s[keep], xy[keep, 1])])
    out[0], out[-1] = xy[0], xy[-1]
    return out


@dataclass(frozen=True)
class Trajectory:
    """An ordered path of N >= 2 points in Image 1 pixel coordinates of one frame.

    Attributes:
        xy_px: (N, 2) float64, x right, y down, read-only.
        frame_id: the frame whose pixel grid the points live in.
        source: who produced it ("pathguide", "executed", "astar", "qwen", ...).
        meta: free-form provenance (JSON-serialisable).
    """

    xy_px: NDArray[np.float64]
    frame_id: str = ""
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        arr = as_points(self.xy_px, name=f"trajectory ({self.source or 'unnamed'})", min_points=2)
        arr.setflags(write=False)
        object.__setattr__(self, "xy_px", arr)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Trajectory):
            return NotImplemented
        return (self.frame_id == other.frame_id and self.source == other.source
                and self.xy_px.shape == other.xy_px.shape
                and bool(np.array_equal(self.xy_px, other.xy_px)))

    __hash__ = None  # type: ignore[assignment]

    def __len__(self) -> int:
        return len(self.xy_px)

    @property
    def start(self) -> NDArray[np.float64]:
        return self.xy_px[0]

    @property
    def end(self) -> NDArray[np.float64]:
        return self.xy_px[-1]

    @property
    def length_px(self) -> float:
        """Arc length in pixels."""
        return float(cumulative_arclength(self.xy_px)[-1])

    def resampled(self, m: int = 16) -> Trajectory:
        """A new trajectory of ``m`` points equally spaced by arc length (endpoints kept)."""
        return Trajectory(resample_polyline(self.xy_px, m), self.frame_id, self.source, dict(self.meta))

    def reversed(self) -> Trajectory:
        return Trajectory(self.xy_px[::-1].copy(), self.frame_id, self.source, dict(self.meta))

    def with_points(self, xy_px: ArrayLike) -> Trajectory:
        return Trajectory(np.asarray(xy_px, dtype=np.float64), self.frame_id, self.source, dict(self.meta))

    def to_list(self) -> list[list[float]]:
        return self.xy_px.tolist()
