"""PathGuides: the human start-target trajectories of a flight (docs/ARCHITECTURE.md).

File format (``pathguides.json``)::

    {"frames": {"<frame_id>": [{"index": 1, "start": [x, y], "target": [x, y],
                                "waypoints": [[x, y], ...]}, ...]}}

All coordinates are Image 1 pixels of that frame (x right, y down). Index 1 is the
forward route the UGV subsequently drove; 2..5 are alternative targets. Within a
frame the indices are unique and lie in 1..5; every PathGuide has >= 2 finite
waypoints whose first and last points are its start and target (within
``endpoint_tol_px``). Keys other than these are kept in ``PathGuide.extra`` and
written back unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scenes.errors import DataFormatError
from scenes.io import read_json, write_json
from scenes.trajectory import Trajectory

MAX_INDEX = 5
#: Largest allowed distance (px) between ``start``/``target`` and the first/last waypoint.
ENDPOINT_TOL_PX = 1.0
_KNOWN_KEYS = ("index", "start", "target", "waypoints")


@dataclass(frozen=True)
class PathGuide:
    """One human PathGuide of one frame.

    Attributes:
        frame_id: the frame whose pixel grid the points live in.
        index: 1..5; 1 = the forward route the UGV drove next.
        start_xy, target_xy: (2,) float64 Image 1 pixels, read-only.
        waypoints: the drawn path (source ``"pathguide"``), starting at ``start_xy``
            and ending at ``target_xy``.
        extra: other keys of the JSON entry, written back unchanged.
    """

    frame_id: str
    index: int
    start_xy: NDArray[np.float64]
    target_xy: NDArray[np.float64]
    waypoints: Trajectory
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for name in ("start_xy", "target_xy"):
            arr = np.array(getattr(self, name), dtype=np.float64).reshape(-1)
            if arr.shape != (2,) or not np.all(np.isfinite(arr)):
                raise DataFormatError(f"PathGuide {self.frame_id}/{self.index}: {name} must be two "
                                      f"finite numbers, got {arr.tolist()}.")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if not isinstance(self.index, (int, np.integer)) or not 1 <= int(self.index) <= MAX_INDEX:
            raise DataFormatError(f"PathGuide {self.frame_id}/{self.index}: index must be an integer "
                                  f"1..{MAX_INDEX}.")
        object.__setattr__(self, "index", int(self.index))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PathGuide):
            return NotImplemented
        return (self.frame_id == other.frame_id and self.index == other.index
                and bool(np.array_equal(self.start_xy, other.start_xy))
                and bool(np.array_equal(self.target_xy, other.target_xy))
                and self.waypoints == other.waypoints)

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def from_points(cls, frame_id: str, index: int, waypoints_xy: Any,
                    extra: dict[str, Any] | None = None) -> PathGuide:
        """Build from an (N, 2) polyline; start and target are its endpoints."""
        traj = Trajectory(np.asarray(waypoints_xy, dtype=np.float64), frame_id, "pathguide",
                          {"index": int(index)})
        return cls(frame_id, index, traj.start.copy(), traj.end.copy(), traj, dict(extra or {}))

    def to_json(self) -> dict[str, Any]:
        return {**self.extra, "index": self.index, "start": self.start_xy.tolist(),
                "target": self.target_xy.tolist(), "waypoints": self.waypoints.to_list()}


def _point(value: Any, what: str, path: Path, where: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataFormatError(f"{where}: '{what}' must be [x, y] numbers, got {value!r:.60}.",
                              path=path) from None
    if arr.shape != (2,):
        raise DataFormatError(f"{where}: '{what}' must be [x, y], got shape {arr.shape}.", path=path)
    if not np.all(np.isfinite(arr)):
        raise DataFormatError(f"{where}: '{what}' is not finite ({arr.tolist()}).", path=path,
                              fix="write finite pixel coordinates")
    return arr


def parse_pathguide(frame_id: str, entry: Any, *, path: Path,
                    endpoint_tol_px: float = ENDPOINT_TOL_PX) -> PathGuide:
    """Validate one JSON entry of ``pathguides.json`` (errors name file, frame and index)."""
    where = f"frame {frame_id!r}"
    if not isinstance(entry, dict):
        raise DataFormatError(f"{where}: each PathGuide must be an object, got {type(entry).__name__}.",
                              path=path)
    index = entry.get("index")
    where = f"frame {frame_id!r} PathGuide index {index!r}"
    for key in _KNOWN_KEYS:
        if key not in entry:
            raise DataFormatError(f"{where}: missing key '{key}'.", path=path,
                                  fix="each PathGuide needs index, start, target and waypoints")
    if isinstance(index, bool) or not isinstance(index, int) or not 1 <= index <= MAX_INDEX:
        raise DataFormatError(f"{where}: index must be an integer 1..{MAX_INDEX}.", path=path,
                              fix="number the PathGuides of a frame 1 (forward route) to 5")
    start = _point(entry["start"], "start", path, where)
    target = _point(entry["target"], "target", path, where)
    try:
        wp = np.asarray(entry["waypoints"], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataFormatError(f"{where}: 'waypoints' must be [[x, y], ...] numbers.", path=path) from None
    if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2:
        raise DataFormatError(f"{where}: 'waypoints' must be >= 2 [x, y] pairs, got shape {wp.shape}.",
                              path=path)
    if not np.all(np.isfinite(wp)):
        i = int(np.flatnonzero(~np.isfinite(wp).all(axis=1))[0])
        raise DataFormatError(f"{where}: waypoint {i} is not finite ({wp[i].tolist()}).", path=path,
                              fix="remove or repair that waypoint")
    for name, point, end in (("start", start, wp[0]), ("target", target, wp[-1])):
        gap = float(np.hypot(*(point - end)))
        if gap > endpoint_tol_px:
            raise DataFormatError(
                f"{where}: '{name}' {point.tolist()} is {gap:.2f} px from the "
                f"{'first' if name == 'start' else 'last'} waypoint {end.tolist()} "
                f"(tolerance {endpoint_tol_px} px).", path=path,
                fix="make the waypoints begin at start and end at target")
    extra = {k: v for k, v in entry.items() if k not in _KNOWN_KEYS}
    traj = Trajectory(wp, frame_id, "pathguide", {"index": index})
    return PathGuide(frame_id, index, start, target, traj, extra)


def read_pathguides(path: str | Path, *,
                    endpoint_tol_px: float = ENDPOINT_TOL_PX) -> dict[str, list[PathGuide]]:
    """Read ``pathguides.json``: frame id -> PathGuides sorted by index.

    Raises :class:`DataFormatError` naming the file, frame and index of anything
    malformed (bad JSON, missing keys, index outside 1..5 or repeated, non-finite
    points, fewer than 2 waypoints, start/target not at the waypoints' ends).
    """
    path = Path(path)
    doc = read_json(path, "PathGuides file")
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), dict):
        raise DataFormatError("expected {\"frames\": {\"<frame_id>\": [PathGuide, ...]}}.", path=path)
    out: dict[str, list[PathGuide]] = {}
    for frame_id, entries in doc["frames"].items():
        if not isinstance(entries, list):
            raise DataFormatError(f"frame {frame_id!r}: expected a list of PathGuides, got "
                                  f"{type(entries).__name__}.", path=path)
        guides = [parse_pathguide(str(frame_id), e, path=path, endpoint_tol_px=endpoint_tol_px)
                  for e in entries]
        seen: set[int] = set()
        for g in guides:
            if g.index in seen:
                raise DataFormatError(f"frame {frame_id!r} PathGuide index {g.index}: index appears "
                                      f"twice.", path=path, fix="each index 1..5 at most once per frame")
            seen.add(g.index)
        out[str(frame_id)] = sorted(guides, key=lambda g: g.index)
    return out


def write_pathguides(path: str | Path,
                     guides: Mapping[str, Iterable[PathGuide]] | Iterable[PathGuide]) -> Path:
    """Write ``pathguides.json`` atomically from frame id -> PathGuides (or a flat list).

    The same validation as :func:`read_pathguides` runs first, so a writer never
    produces a file its reader refuses.
    """
    path = Path(path)
    if isinstance(guides, Mapping):
        flat = [g for gs in guides.values() for g in gs]
    else:
        flat = list(guides)
    frames: dict[str, list[dict[str, Any]]] = {}
    for g in flat:
        frames.setdefault(g.frame_id, []).append(g.to_json())
    for frame_id, entries in frames.items():
        entries.sort(key=lambda e: e["index"])
        indices = [e["index"] for e in entries]
        if len(set(indices)) != len(indices):
            raise DataFormatError(f"frame {frame_id!r}: PathGuide indices {indices} repeat.", path=path)
        for e in entries:
            parse_pathguide(frame_id, e, path=path)
    return write_json(path, {"frames": frames})
