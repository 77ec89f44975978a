"""Reading the synthetic flight's ``ground_truth/`` folder back (for tests and evaluation)."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from scenes.coords import apply_homography
from scenes.errors import DataFormatError, MissingFileError
from scenes.io import read_json


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of a synthetic flight.

    Attributes:
        frame_ids: in sequence order.
        H_frame_from_world: frame id -> (3, 3) float64, world-mosaic px -> frame px.
        H_ref_from_cur: (ref id, cur id) -> (3, 3), frame t+1 px -> frame t px.
        ugv_xy: frame id -> (2,) float64 UGV centre in that frame's px.
        ugv_world: frame id -> (2,) float64 UGV centre in world px.
        timestamp_s: frame id -> seconds since the flight's start.
        root: the ``ground_truth`` folder.
        ugv_heading_deg: frame id -> the UGV's true heading (degrees, x towards y, world px).
    """

    frame_ids: tuple[str, ...]
    H_frame_from_world: dict[str, NDArray[np.float64]]
    H_ref_from_cur: dict[tuple[str, str], NDArray[np.float64]]
    ugv_xy: dict[str, NDArray[np.float64]]
    ugv_world: dict[str, NDArray[np.float64]]
    timestamp_s: dict[str, float]
    root: Path
    ugv_heading_deg: dict[str, float] = field(default_factory=dict)

    def H_world_from_frame(self, frame_id: str) -> NDArray[np.float64]:
        H = np.linalg.inv(self.H_frame_from_world[frame_id])
        return H / H[2, 2]

    def H_between(self, ref: str, cur: str) -> NDArray[np.float64]:
        """(3, 3) mapping frame ``cur`` px into frame ``ref`` px (via the world)."""
        H = self.H_frame_from_world[ref] @ self.H_world_from_frame(cur)
        return H / H[2, 2]

    def mask(self, frame_id: str) -> NDArray[np.uint8]:
        """(H, W) uint8 true class ids of a frame."""
        path = self.root / "masks" / f"{frame_id}.png"
        m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise MissingFileError(path, "ground-truth class mask")
        return np.asarray(m, dtype=np.uint8)


def read_ground_truth(flight_root: str | Path) -> GroundTruth:
    """Read ``<flight>/ground_truth`` written by :func:`synthetic.generate_flight`."""
    root = Path(flight_root) / "ground_truth"
    hom = read_json(root / "homographies.json", "ground-truth homographies")
    try:
        hfw = {fid: np.asarray(v["H_frame_from_world"], dtype=np.float64)
               for fid, v in hom["frames"].items()}
        pairs = {(p["ref"], p["cur"]): np.asarray(p["H_ref_from_cur"], dtype=np.float64)
                 for p in hom["pairs"]}
    except (KeyError, TypeError, ValueError) as err:
        raise DataFormatError(f"malformed ground truth ({err}).", path=root / "homographies.json") from None
    ugv_xy: dict[str, NDArray[np.float64]] = {}
    ugv_world: dict[str, NDArray[np.float64]] = {}
    order: list[str] = []
    stamps: dict[str, float] = {}
    headings: dict[str, float] = {}
    path = root / "ugv_gt.csv"
    if not path.is_file():
        raise MissingFileError(path, "ground-truth UGV track")
    with path.open(newline="", encoding="utf-8") as fh:
        for line, row in enumerate(csv.DictReader(fh), start=2):
            try:
                _ = [float(row[k]) for k in ("timestamp_s", "x_px", "y_px", "world_x", "world_y", "heading_deg")]
            except (KeyError, TypeError, ValueError):
                raise DataFormatError(f"bad row {row!r}.", path=path, line=line) from None
            fid = row["frame_id"]
            order.append(fid)
            ugv_xy[fid] = np.array([float(row["x_px"]), float(row["y_px"])])
            ugv_world[fid] = np.array([float(row["world_x"]), float(row["world_y"])])
            stamps[fid] = float(row["timestamp_s"])
            headings[fid] = float(row["heading_deg"])
    return GroundTruth(tuple(order), hfw, pairs, ugv_xy, ugv_world, stamps, root, headings)


def has_ground_truth(flight_root: str | Path) -> bool:
    """The flight folder holds a synthetic flight's ``ground_truth/`` (homographies and track)."""
    root = Path(flight_root) / "ground_truth"
    return (root / "homographies.json").is_file() and (root / "ugv_gt.csv").is_file()


def executed_track_errors(truth: GroundTruth, frame_id: str, waypoints: NDArray[np.float64],
                          provenance: list[dict[str, object]]) -> NDArray[np.float64]:
    """(N,) px distances between a recovered executed track and the true one, point by point.

    Point k of the recovered track (``waypoints[k]``, frame ``frame_id`` px) is the UGV in
    frame ``provenance[k]["frame"]`` carried into ``frame_id``; the true point is the UGV's
    true position in that frame mapped with the true homographies. The error therefore
    holds registration and localisation together.
    """
    wp = np.asarray(waypoints, dtype=np.float64)
    if len(provenance) != len(wp):
        raise DataFormatError(f"{len(wp)} track points but {len(provenance)} provenance entries.",
                              fix="regenerate the executed tracks with `udav tracks`")
    true = np.stack([apply_homography(truth.H_between(frame_id, str(p["frame"])),
                                      truth.ugv_xy[str(p["frame"])][None])[0] for p in provenance])
    return np.asarray(np.hypot(*(wp - true).T), dtype=np.float64)
