"""A lone PathGuides file as a query source: the flight it belongs to, with its PathGuides.

``udav plan``, ``udav tracks`` and the planners accept a ``pathguides.json`` (or another file
of that format kept beside a flight's ``flight.json``) where they accept a flight folder.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from scenes.errors import DataFormatError
from scenes.flight import FlightData, read_flight
from scenes.pathguides import ENDPOINT_TOL_PX, read_pathguides

__all__ = ["flight_of_pathguides", "is_pathguides_file"]


def is_pathguides_file(path: str | Path) -> bool:
    """True when ``path`` is a file holding one JSON object with a ``frames`` key (the
    ``pathguides.json`` format) rather than JSONL records."""
    p = Path(path)
    if not p.is_file() or p.suffix.lower() == ".jsonl":
        return False
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError):  # JSONL (several objects), or not text
        return False
    return isinstance(doc, dict) and "frames" in doc and "query_id" not in doc


def flight_of_pathguides(path: str | Path, *,
                         endpoint_tol_px: float = ENDPOINT_TOL_PX) -> FlightData:
    """The flight a PathGuides file belongs to, with that file's PathGuides.

    ``path`` is a flight's ``pathguides.json`` (or another file of the same format beside
    ``flight.json``: then its PathGuides replace the flight's own). The folder holding it
    gives the flight's name and frames, which a query needs (its id and image).
    """
    path = Path(path)
    root = path.parent
    if not (root / "flight.json").is_file():
        raise DataFormatError(
            "is a PathGuides file, but its folder holds no flight.json, so its queries have no "
            "flight name or frames.", path=path,
            fix="pass the flight folder, or keep the PathGuides file in its flight folder")
    fd = read_flight(root, endpoint_tol_px=endpoint_tol_px)
    if path.name == "pathguides.json":
        return fd
    guides = read_pathguides(path, endpoint_tol_px=endpoint_tol_px)
    known = set(fd.frame_ids)
    for fid in guides:
        if fid not in known:
            raise DataFormatError(f"frame {fid!r} has PathGuides but is not in {root / 'frames.csv'}.",
                                  path=path, fix="add the frame to frames.csv or drop its entry")
    return dataclasses.replace(fd, pathguides=guides)
