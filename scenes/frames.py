"""Frames, sequences (flights) and planning queries."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from scenes.errors import DataFormatError
from scenes.trajectory import Trajectory, as_points

Split = Literal["train", "val", "test", "unassigned"]
SPLITS: tuple[str, ...] = ("train", "val", "test", "unassigned")


@dataclass(frozen=True)
class Frame:
    """One UAV frame of a flight.

    Attributes:
        frame_id: unique within the flight (the ``frames.csv`` value).
        path: image file.
        timestamp_s: seconds since the flight's start.
        lat, lon, alt_m, heading_deg: optional UAV pose (WGS84 degrees, metres above
            ground, degrees clockwise from north).
        width, height: pixel size when known (0 = unknown until read).
        abs_alt_m: optional altitude above sea level (metres), e.g. a DJI SRT's ``abs_alt``.
        gimbal_pitch_deg, gimbal_roll_deg, gimbal_yaw_deg: optional camera gimbal attitude in
            the earth frame, DJI's convention (degrees; pitch -90 = looking straight down,
            yaw clockwise from north), e.g. a DJI SRT's ``gb_pitch`` / ``gb_roll`` / ``gb_yaw``.
            Registration chooses each pair's motion model from it (``registration.motion``).
    """

    frame_id: str
    path: Path
    timestamp_s: float
    lat: float | None = None
    lon: float | None = None
    alt_m: float | None = None
    heading_deg: float | None = None
    width: int = 0
    height: int = 0
    abs_alt_m: float | None = None
    gimbal_pitch_deg: float | None = None
    gimbal_roll_deg: float | None = None
    gimbal_yaw_deg: float | None = None

    def load_rgb(self) -> NDArray[np.uint8]:
        """Read the image as (H, W, 3) uint8 RGB; a bad file raises a clear error."""
        from scenes.images import read_rgb

        return read_rgb(self.path)


@dataclass(frozen=True)
class Sequence:
    """The ordered frames of one flight (ordered by ``frames.csv``)."""

    name: str
    frames: tuple[Frame, ...]
    root: Path | None = None
    gsd_m: float | None = None
    camera: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        ids = [f.frame_id for f in self.frames]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise DataFormatError(f"flight {self.name!r}: frame id {dup!r} appears twice.",
                                  path=self.root, fix="make frame ids unique in frames.csv")

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def index_of(self, frame_id: str) -> int:
        for i, f in enumerate(self.frames):
            if f.frame_id == frame_id:
                return i
        raise DataFormatError(f"flight {self.name!r} has no frame {frame_id!r}.", path=self.root)

    def frame(self, frame_id: str) -> Frame:
        return self.frames[self.index_of(frame_id)]


def make_query_id(flight: str, frame_id: str, index: int) -> str:
    """``<flight>/<frame_id>/<pathguide index>`` (docs/ARCHITECTURE.md)."""
    return f"{flight}/{frame_id}/{index}"


def parse_query_id(query_id: str) -> tuple[str, str, int]:
    parts = query_id.split("/")
    if len(parts) < 3:
        raise DataFormatError(f"query id {query_id!r} is not '<flight>/<frame_id>/<index>'.")
    try:
        index = int(parts[-1])
    except ValueError:
        raise DataFormatError(f"query id {query_id!r}: index {parts[-1]!r} is not an integer.") from None
    return parts[0], "/".join(parts[1:-1]), index


@dataclass(frozen=True)
class PlanningQuery:
    """A start-target planning problem on one frame, with its human reference.

    Attributes:
        query_id: ``<flight>/<frame_id>/<index>``.
        flight, frame_id: where it lives.
        index: PathGuide index 1..5; 1 is the forward route the UGV subsequently drove.
        start_xy, target_xy: (2,) float64 Image 1 pixels.
        reference: the PathGuide trajectory (or None when only start/target are known).
        split: "train" / "val" / "test" / "unassigned".
        image_path: the frame's image file.
    """

    query_id: str
    flight: str
    frame_id: str
    index: int
    start_xy: NDArray[np.float64]
    target_xy: NDArray[np.float64]
    reference: Trajectory | None = None
    split: str = "unassigned"
    image_path: Path | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_xy", as_points([self.start_xy], name="start")[0])
        object.__setattr__(self, "target_xy", as_points([self.target_xy], name="target")[0])
        if self.split not in SPLITS:
            raise DataFormatError(f"query {self.query_id}: split {self.split!r} not in {SPLITS}.")
        if self.index < 1:
            raise DataFormatError(f"query {self.query_id}: PathGuide index must be >= 1, got {self.index}.")

    @property
    def straight_line(self) -> Trajectory:
        """The start-target segment (used to substitute invalid predictions when asked)."""
        return Trajectory(np.vstack([self.start_xy, self.target_xy]), self.frame_id, "straight")

    @property
    def start_target_dist_px(self) -> float:
        return float(np.linalg.norm(self.target_xy - self.start_xy))
