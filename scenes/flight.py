"""A real flight on disk: the reader and the adapter seam (its writer is :mod:`ingest.writer`).

Layout::

    FLIGHT/
      flight.json              {"name": "D1", "gsd_m": 0.03 (optional), "camera": {...} (optional)}
      frames/                  full-rate UAV frames, any image format, ordered by frames.csv
      frames.csv               frame_id,file,timestamp_s[,lat,lon,alt_m,heading_deg,
                               abs_alt_m,gimbal_pitch_deg,gimbal_roll_deg,gimbal_yaw_deg]
      labels/<frame_id>.json   LabelMe JSON for annotated frames (imagePath relative to the JSON)
      pathguides.json          see scenes.pathguides (optional: a flight without annotations)
      ugv.csv                  frame_id,x_px,y_px[,source]   (optional)

``name`` is a plain name, not a path (:func:`scenes.names.check_name`: no ``/``, not ``..``,
no leading ``.``): it names the flight's folders in a run and the first part of its query ids.
``file`` in ``frames.csv`` is a path relative to ``frames/`` (``f0001.jpg``); a path
relative to the flight root (``frames/f0001.jpg``) is accepted too. Paths may not
leave the flight folder: an absolute path, or one whose ``..`` steps climb out of it, is
refused. Symbolic links are followed, so frames kept on another disk are fine: ``frames/``
may be a link, or hold links to the images. ``flight.json``'s ``camera`` may give
``width`` and ``height`` (pixels), which then fill :attr:`Frame.width` / :attr:`Frame.height`.
The optional ``abs_alt_m`` and ``gimbal_*_deg`` columns (written by ``udav ingest video
--srt`` from a DJI SRT) are described at :class:`scenes.frames.Frame`.

Adapters: a dataset whose raw layout differs (GA3T's original release is not public
here) plugs in a function ``fn(root: Path) -> FlightData`` with
:func:`register_adapter` and is then read with ``read_flight(root, adapter="name")``.
An adapter may either build a :class:`FlightData` directly or convert the raw files
into this layout with :func:`ingest.writer.write_flight` and return ``read_flight(converted)``.
"""

from __future__ import annotations

import csv
import difflib
import math
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scenes.errors import DataFormatError, MissingFileError
from scenes.frames import SPLITS, Frame, PlanningQuery, Sequence, make_query_id
from scenes.io import read_json
from scenes.names import check_name
from scenes.pathguides import ENDPOINT_TOL_PX, PathGuide, read_pathguides
from scenes.records import ReferenceRecord

FRAMES_REQUIRED = ("frame_id", "file", "timestamp_s")
FRAMES_OPTIONAL = ("lat", "lon", "alt_m", "heading_deg", "abs_alt_m", "gimbal_pitch_deg",
                   "gimbal_roll_deg", "gimbal_yaw_deg")
UGV_REQUIRED = ("frame_id", "x_px", "y_px")
UGV_OPTIONAL = ("source",)


@dataclass(frozen=True)
class FlightData:
    """Everything a flight folder holds, validated.

    Attributes:
        name: flight name (``flight.json``), the first part of every query id.
        root: the flight folder.
        sequence: the frames in ``frames.csv`` order.
        pathguides: frame id -> PathGuides sorted by index (frames without any are absent).
        labels: frame id -> LabelMe JSON path for annotated frames.
        ugv_xy: frame id -> (2,) float64 UGV position in that frame's pixels (``ugv.csv``).
        ugv_source: frame id -> provenance of that UGV position ("" when not given).
        gsd_m: metres per pixel when known.
        meta: the full ``flight.json`` content.
    """

    name: str
    root: Path
    sequence: Sequence
    pathguides: dict[str, list[PathGuide]] = field(default_factory=dict)
    labels: dict[str, Path] = field(default_factory=dict)
    ugv_xy: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    ugv_source: dict[str, str] = field(default_factory=dict)
    gsd_m: float | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def frame_ids(self) -> list[str]:
        return [f.frame_id for f in self.sequence]

    def label_path(self, frame_id: str) -> Path | None:
        """The LabelMe JSON of ``frame_id``, or None when the frame is not annotated."""
        return self.labels.get(frame_id)

    @property
    def annotated_frames(self) -> list[str]:
        """Frame ids with PathGuides, in sequence order."""
        return [f for f in self.frame_ids if f in self.pathguides]

    def queries(self, splits: Mapping[str, str] | None = None) -> list[PlanningQuery]:
        """One :class:`PlanningQuery` per PathGuide, in sequence then index order.

        Args:
            splits: frame id -> "train" / "val" / "test"; frames not in it are
                "unassigned". None: all "unassigned".
        """
        out: list[PlanningQuery] = []
        for fid in self.annotated_frames:
            split = "unassigned" if splits is None else splits.get(fid, "unassigned")
            if split not in SPLITS:
                raise DataFormatError(f"flight {self.name!r} frame {fid!r}: split {split!r} not in "
                                      f"{SPLITS}.")
            frame = self.sequence.frame(fid)
            for g in self.pathguides[fid]:
                out.append(PlanningQuery(make_query_id(self.name, fid, g.index), self.name, fid,
                                         g.index, g.start_xy, g.target_xy, g.waypoints, split,
                                         frame.path))
        return out

    def references(self) -> list[ReferenceRecord]:
        """The PathGuides as ``kind="pathguide"`` reference records (docs/ARCHITECTURE.md, "Records")."""
        return [ReferenceRecord(q.query_id, self.name, q.frame_id, "pathguide",
                                np.asarray(q.reference.xy_px)) for q in self.queries()
                if q.reference is not None]


# ---------------------------------------------------------------- adapters

FlightAdapter = Callable[[Path], FlightData]
_ADAPTERS: dict[str, FlightAdapter] = {}


def register_adapter(name: str, fn: FlightAdapter) -> None:
    """Register ``fn(root) -> FlightData`` for a raw dataset layout under ``name``."""
    if not name or name == "native":
        raise ValueError(f"adapter name {name!r} is reserved or empty")
    _ADAPTERS[name] = fn


def available_adapters() -> list[str]:
    return ["native", *sorted(_ADAPTERS)]


def read_flight(root: str | Path, adapter: str | None = None, *,
                endpoint_tol_px: float = ENDPOINT_TOL_PX) -> FlightData:
    """Read and validate a flight folder (layout in the module docstring).

    Args:
        root: the flight folder.
        adapter: None or "native" for this layout, else a name given to
            :func:`register_adapter`.
        endpoint_tol_px: how far (px) a PathGuide's start/target may lie from its
            first/last waypoint (see :func:`scenes.pathguides.read_pathguides`).
    """
    root = Path(root)
    if adapter not in (None, "native"):
        if adapter not in _ADAPTERS:
            raise DataFormatError(f"unknown flight adapter {adapter!r}; known: "
                                  f"{', '.join(available_adapters())}.",
                                  fix="register it with scenes.flight.register_adapter")
        return _ADAPTERS[adapter](root)
    if not root.is_dir():
        raise MissingFileError(root, "flight folder", "pass the folder holding flight.json")
    meta = read_json(root / "flight.json", "flight.json")
    if not isinstance(meta, dict):
        raise DataFormatError("flight.json must be an object with at least 'name'.",
                              path=root / "flight.json")
    name = meta.get("name")
    if not isinstance(name, str) or not name:
        raise DataFormatError(f"'name' must be a non-empty string, got {name!r}.",
                              path=root / "flight.json", fix='give the flight a name, e.g. "name": "D1"')
    name = check_name(name, "flight name", path=root / "flight.json",
                      fix="set 'name' in flight.json to a plain name such as 'D1' (letters, digits, '-', "
                      "'_' and '.', not first); it names the flight's folders in a run")
    gsd = meta.get("gsd_m")
    if gsd is not None and (not isinstance(gsd, (int, float)) or isinstance(gsd, bool)
                            or not math.isfinite(gsd) or gsd <= 0):
        raise DataFormatError(f"'gsd_m' must be a positive number, got {gsd!r}.",
                              path=root / "flight.json")
    camera = meta.get("camera") or {}
    if not isinstance(camera, dict):
        raise DataFormatError(f"'camera' must be an object, got {camera!r}.", path=root / "flight.json")
    for key in ("width", "height"):
        v = camera.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise DataFormatError(f"camera.{key} must be a positive integer (pixels), got {v!r}.",
                                  path=root / "flight.json")
    frames = read_frames_csv(root / "frames.csv", root, camera)
    seq = Sequence(name, tuple(frames), root, None if gsd is None else float(gsd),
                   {k: v for k, v in camera.items() if isinstance(v, (int, float))})
    known = {f.frame_id for f in frames}

    guides: dict[str, list[PathGuide]] = {}
    pg_path = root / "pathguides.json"
    if pg_path.exists():
        guides = read_pathguides(pg_path, endpoint_tol_px=endpoint_tol_px)
        for fid in guides:
            if fid not in known:
                raise DataFormatError(f"frame {fid!r} has PathGuides but is not in frames.csv.",
                                      path=pg_path, fix="add the frame to frames.csv or drop its entry")

    labels: dict[str, Path] = {}
    label_dir = root / "labels"
    if label_dir.is_dir():
        for p in sorted(label_dir.glob("*.json")):
            if p.stem not in known:
                raise DataFormatError(f"label file for frame {p.stem!r}, which is not in frames.csv.",
                                      path=p, fix="name label files <frame_id>.json")
            labels[p.stem] = p

    ugv_xy: dict[str, NDArray[np.float64]] = {}
    ugv_source: dict[str, str] = {}
    if (root / "ugv.csv").exists():
        ugv_xy, ugv_source = read_ugv_csv(root / "ugv.csv", known)
    return FlightData(name, root, seq, guides, labels, ugv_xy, ugv_source,
                      None if gsd is None else float(gsd), meta)


# ---------------------------------------------------------------- CSV readers

def _check_header(header: list[str] | None, required: Iterable[str], optional: Iterable[str],
                  path: Path) -> list[str]:
    if not header:
        raise DataFormatError("empty file (no header line).", path=path, line=1,
                              fix=f"start with the header {','.join(required)}")
    cols = [h.strip() for h in header]
    allowed = [*required, *optional]
    for c in cols:
        if c not in allowed:
            near = difflib.get_close_matches(c, allowed, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise DataFormatError(f"unknown column {c!r}{hint}; allowed: {', '.join(allowed)}.",
                                  path=path, line=1)
    for c in required:
        if c not in cols:
            raise DataFormatError(f"missing column {c!r}; header is {','.join(cols)}.", path=path,
                                  line=1, fix=f"the header must contain {','.join(required)}")
    if len(set(cols)) != len(cols):
        raise DataFormatError(f"repeated column in header {','.join(cols)}.", path=path, line=1)
    return cols


def _rows(path: Path, required: tuple[str, ...], optional: tuple[str, ...],
          what: str) -> Iterable[tuple[int, dict[str, str]]]:
    if not path.is_file():
        raise MissingFileError(path, what)
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:  # -sig: spreadsheet exports
            reader = csv.reader(fh)
            cols = _check_header(next(reader, None), required, optional, path)
            for row in reader:
                line = reader.line_num
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != len(cols):
                    raise DataFormatError(f"{len(row)} fields, header has {len(cols)}.", path=path,
                                          line=line)
                yield line, {c: v.strip() for c, v in zip(cols, row, strict=True)}
    except UnicodeDecodeError:
        raise DataFormatError("not UTF-8 text.", path=path, fix="save the CSV as UTF-8") from None
    except csv.Error as err:
        raise DataFormatError(f"malformed CSV ({err}).", path=path) from None


def _number(text: str, col: str, path: Path, line: int, *, optional: bool) -> float | None:
    if text == "" and optional:
        return None
    try:
        value = float(text)
    except ValueError:
        raise DataFormatError(f"{col} {text!r} is not a number.", path=path, line=line) from None
    if not math.isfinite(value):
        raise DataFormatError(f"{col} {text!r} is not finite.", path=path, line=line)
    return value


def inside_folder(root: str | Path, rel: str | Path) -> Path | None:
    """``root / rel`` with its ``.`` and ``..`` steps removed, or None when they climb out of
    ``root``.

    The check is on the path as written, not on where symbolic links lead: a link inside
    ``root`` (``frames/`` on another disk, a frame that links to one) stays inside, while
    ``..`` cannot climb out. Because the returned path has no ``..`` left, the operating
    system cannot climb out through a link either (``link/../..``).
    """
    base = Path(os.path.abspath(root))
    joined = Path(os.path.normpath(base / rel))
    if joined != base and not joined.is_relative_to(base):
        return None
    return Path(os.path.normpath(Path(root) / rel))  # relative when root is


def _resolve_image(root: Path, file: str, path: Path, line: int) -> Path:
    if not file:
        raise DataFormatError("empty 'file'.", path=path, line=line)
    rel = Path(file)
    if rel.is_absolute():
        raise DataFormatError(f"file {file!r} is absolute.", path=path, line=line,
                              fix="give paths relative to the frames/ folder")
    found = [inside_folder(root, Path("frames") / rel), inside_folder(root, rel)]
    candidates = [c for c in found if c is not None]
    if len(candidates) < len(found):
        raise DataFormatError(f"file {file!r} leaves the flight folder (its '..' steps climb out "
                              "of it).", path=path, line=line,
                              fix="keep frames inside FLIGHT/frames/ (a symbolic link there may "
                                  "point to another disk)")
    for cand in candidates:
        if cand.is_file():
            return cand
    raise MissingFileError(candidates[0], f"image {file!r} named on {path.name} line {line}",
                           "add the image to frames/ or fix the 'file' column")


def read_frames_csv(path: str | Path, root: str | Path | None = None,
                    camera: Mapping[str, Any] | None = None) -> list[Frame]:
    """Read ``frames.csv`` into :class:`Frame` objects in file order.

    Columns: frame_id, file, timestamp_s (required), lat, lon, alt_m, heading_deg, abs_alt_m,
    gimbal_pitch_deg, gimbal_roll_deg, gimbal_yaw_deg (optional; empty cells allowed). Errors name the file and line: unknown column,
    missing or duplicated frame id, bad or decreasing timestamp, missing image file.
    """
    path = Path(path)
    root = Path(root) if root is not None else path.parent
    camera = camera or {}
    width, height = int(camera.get("width", 0) or 0), int(camera.get("height", 0) or 0)
    frames: list[Frame] = []
    seen: dict[str, int] = {}
    last_t = -math.inf
    for line, row in _rows(path, FRAMES_REQUIRED, FRAMES_OPTIONAL, "frames.csv"):
        fid = row["frame_id"]
        if not fid or "/" in fid:
            raise DataFormatError(f"frame_id {fid!r} must be non-empty and contain no '/'.",
                                  path=path, line=line)
        if fid in seen:
            raise DataFormatError(f"frame_id {fid!r} already on line {seen[fid]}.", path=path,
                                  line=line, fix="frame ids must be unique")
        seen[fid] = line
        t = _number(row["timestamp_s"], "timestamp_s", path, line, optional=False)
        assert t is not None
        if t < last_t:
            raise DataFormatError(f"timestamp_s {t} is earlier than the previous row's {last_t}.",
                                  path=path, line=line, fix="order frames.csv by time")
        last_t = t
        opt = {c: _number(row.get(c, ""), c, path, line, optional=True) for c in FRAMES_OPTIONAL}
        image = _resolve_image(root, row["file"], path, line)
        frames.append(Frame(fid, image, t, opt["lat"], opt["lon"], opt["alt_m"], opt["heading_deg"],
                            width, height, opt["abs_alt_m"], opt["gimbal_pitch_deg"],
                            opt["gimbal_roll_deg"], opt["gimbal_yaw_deg"]))
    if not frames:
        raise DataFormatError("no frames listed.", path=path, fix="add one row per UAV frame")
    return frames


def read_ugv_csv(path: str | Path, known_frames: Iterable[str] | None = None
                 ) -> tuple[dict[str, NDArray[np.float64]], dict[str, str]]:
    """Read ``ugv.csv``: frame id -> (2,) float64 pixel position, and frame id -> source."""
    path = Path(path)
    known = set(known_frames) if known_frames is not None else None
    xy: dict[str, NDArray[np.float64]] = {}
    src: dict[str, str] = {}
    lines: dict[str, int] = {}
    for line, row in _rows(path, UGV_REQUIRED, UGV_OPTIONAL, "ugv.csv"):
        fid = row["frame_id"]
        if known is not None and fid not in known:
            raise DataFormatError(f"frame_id {fid!r} is not in frames.csv.", path=path, line=line)
        if fid in lines:
            raise DataFormatError(f"frame_id {fid!r} already on line {lines[fid]}.", path=path, line=line)
        lines[fid] = line
        x = _number(row["x_px"], "x_px", path, line, optional=False)
        y = _number(row["y_px"], "y_px", path, line, optional=False)
        arr = np.array([x, y], dtype=np.float64)
        arr.setflags(write=False)
        xy[fid] = arr
        src[fid] = row.get("source", "")
    return xy, src
