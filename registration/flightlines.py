"""Flight lines of a survey from EXIF GPS: which consecutive photos share a straight leg.

Survey flights ("lawnmower" patterns) fly straight legs joined by turns; consecutive
photos within a leg overlap strongly, photos across a turn may not. This splits an
ordered photo list into legs by the bearing between successive GPS fixes.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from scenes.errors import DataFormatError

EARTH_RADIUS_M = 6_371_008.8


def read_exif_latlon(path: str | Path) -> tuple[float, float] | None:
    """(lat, lon) WGS84 degrees from a photo's EXIF GPS block, or None when absent."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            gps = im.getexif().get_ifd(0x8825)
    except OSError as err:
        raise DataFormatError(f"cannot read EXIF ({err}).", path=path) from None
    if not gps or 2 not in gps or 4 not in gps:
        return None

    def deg(v: tuple[float, float, float], ref: str) -> float:
        x = float(v[0]) + float(v[1]) / 60.0 + float(v[2]) / 3600.0
        return -x if ref in ("S", "W") else x

    return deg(gps[2], gps.get(1, "N")), deg(gps[4], gps.get(3, "E"))


def local_en_m(latlon: NDArray[np.float64], origin: tuple[float, float] | None = None) -> NDArray[np.float64]:
    """(N, 2) east/north metres of (N, 2) lat/lon degrees in a local tangent plane.

    Equirectangular approximation around ``origin`` (default: the first point); the
    error is below 0.1 % within a few kilometres, far below GPS noise.
    """
    ll = np.asarray(latlon, dtype=np.float64).reshape(-1, 2)
    lat0, lon0 = origin if origin is not None else (float(ll[0, 0]), float(ll[0, 1]))
    east = np.deg2rad(ll[:, 1] - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    north = np.deg2rad(ll[:, 0] - lat0) * EARTH_RADIUS_M
    return np.column_stack([east, north])


def split_flight_lines(latlon: NDArray[np.float64], *, max_turn_deg: float = 30.0) -> list[list[int]]:
    """Split an ordered track of (N, 2) lat/lon fixes into straight legs (lists of indices).

    A leg continues while the bearing of each step stays within ``max_turn_deg`` of the
    leg's first step; a photo whose incoming step turns further starts a new leg. Two
    photos of one leg are then consecutive photos with no turn between them.
    """
    en = local_en_m(latlon)
    n = len(en)
    if n == 0:
        return []
    lines: list[list[int]] = [[0]]
    ref_bearing: float | None = None
    for i in range(1, n):
        d = en[i] - en[i - 1]
        bearing = math.degrees(math.atan2(d[0], d[1]))
        if ref_bearing is None:
            ref_bearing = bearing
            lines[-1].append(i)
            continue
        turn = abs((bearing - ref_bearing + 180.0) % 360.0 - 180.0)
        if turn <= max_turn_deg:
            lines[-1].append(i)
        else:
            lines.append([i])
            ref_bearing = None
    return lines
