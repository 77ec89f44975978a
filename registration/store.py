"""Files of the register stage: ``homographies.json`` and the frame sources it reads.

``homographies.json`` (written atomically, re-written as pairs finish so a killed run
resumes where it stopped)::

    {"version": 1, "convention": "...", "config_hash": str, "config": {...},
     "frames": [{"frame_id", "size": [w, h] | null}, ...],
     "pairs": [{"ref_frame": t, "cur_frame": t+1, "kind": "consecutive",
                "H_ref_from_cur": 3x3 | null, "status": "ok"|"weak"|"failed",
                "reason", "n_matches", "n_inliers", "inlier_ratio", "rmse_px",
                "working_scale", "method", "overlap", "coverage", "config_hash",
                "details"}, ...],
     "links": [... the same for bridge / keyframe / skip2 links ...],
     "chains": [{"index", "frames", "drift_cycle_median_px", ...}],
     "gaps": [{"before", "after", "reason"}], "summary": {...}}

``H_ref_from_cur`` maps pixels of ``cur_frame`` (the later frame) into ``ref_frame``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from registration.chain import Link, SequenceRegistration
from scenes.errors import DataFormatError, MissingFileError
from scenes.frames import Frame, Sequence
from scenes.io import read_json, to_jsonable, write_json

HOMOGRAPHIES = "homographies.json"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


def write_registration(out_dir: str | Path, reg: SequenceRegistration, config: Any = None) -> Path:
    """Write ``out_dir/homographies.json`` atomically."""
    doc = reg.to_json()
    if config is not None:
        doc["config"] = to_jsonable(config)
    return write_json(Path(out_dir) / HOMOGRAPHIES, doc)


def read_registration(path: str | Path) -> SequenceRegistration:
    """Read ``homographies.json`` (``path`` is the file or its folder)."""
    p = Path(path)
    if p.is_dir():
        p = p / HOMOGRAPHIES
    obj = read_json(p, "registration (homographies.json)")
    try:
        return SequenceRegistration.from_json(obj)
    except (KeyError, TypeError, ValueError) as err:
        raise DataFormatError(f"malformed registration file ({type(err).__name__}: {err}).", path=p,
                              fix="re-run `udav register`") from None


def cached_links(path: str | Path) -> dict[str, Link]:
    """Links of an existing ``homographies.json`` by key (empty when absent or unreadable)."""
    p = Path(path)
    if p.is_dir():
        p = p / HOMOGRAPHIES
    if not p.is_file():
        return {}
    try:
        reg = read_registration(p)
    except DataFormatError:
        return {}
    return {lk.key: lk for lk in reg.links}


@dataclass(frozen=True)
class FrameSource:
    """The frames of a sequence folder: a flight (``frames.csv``) or a plain image folder."""

    name: str
    sequence: Sequence
    flight: Any = None  # scenes.flight.FlightData when the folder is a flight

    @property
    def frame_ids(self) -> list[str]:
        return [f.frame_id for f in self.sequence]

    def load(self, frame_id: str) -> NDArray[np.uint8]:
        return self.sequence.frame(frame_id).load_rgb()

    def label_path(self, frame_id: str) -> Path | None:
        return None if self.flight is None else self.flight.label_path(frame_id)


def open_sequence(root: str | Path) -> FrameSource:
    """A flight folder (with ``flight.json``/``frames.csv``) or a folder of images.

    A plain folder is ordered by file name; frame ids are the file stems.
    """
    root = Path(root)
    if not root.is_dir():
        raise MissingFileError(root, "sequence folder", "pass a flight folder or a folder of images")
    if (root / "frames.csv").is_file():
        from scenes.flight import read_flight

        fl = read_flight(root)
        return FrameSource(fl.name, fl.sequence, fl)
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(files) < 2:
        raise DataFormatError(f"found {len(files)} image(s); a sequence needs at least 2.", path=root,
                              fix="pass a flight folder (frames.csv) or a folder of frames")
    frames = tuple(Frame(p.stem, p, float(i)) for i, p in enumerate(files))
    return FrameSource(root.name, Sequence(root.name, frames, root))
