"""The one place that converts between pixel coordinates and array indices.

Convention (docs/ARCHITECTURE.md, "Coordinates"): image coordinates are float pixels ``xy_px`` in the full UAV
frame, x to the right, y down, the centre of the top-left pixel at (0, 0). Array
indices are ``rc`` = (row, col). Hence ``row = y`` and ``col = x``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def xy_to_rc(xy_px: ArrayLike) -> NDArray[np.int64]:
    """Round (..., 2) float pixel coordinates (x, y) to (..., 2) int64 indices (row, col)."""
    xy = np.asarray(xy_px, dtype=np.float64)
    return np.rint(xy[..., ::-1]).astype(np.int64)


def rc_to_xy(rc: ArrayLike) -> NDArray[np.float64]:
    """(..., 2) indices (row, col) -> (..., 2) float64 pixel coordinates (x, y) of cell centres."""
    return np.asarray(rc, dtype=np.float64)[..., ::-1].copy()


def inside_image(xy_px: ArrayLike, width: int, height: int) -> NDArray[np.bool_]:
    """True where a point lies within the image's pixel area ``[-0.5, W-0.5] x [-0.5, H-0.5]``."""
    xy = np.asarray(xy_px, dtype=np.float64)
    return (
        (xy[..., 0] >= -0.5)
        & (xy[..., 0] <= width - 0.5)
        & (xy[..., 1] >= -0.5)
        & (xy[..., 1] <= height - 0.5)
    )


def apply_homography(H: ArrayLike, xy_px: ArrayLike) -> NDArray[np.float64]:
    """Map (N, 2) points through a 3x3 homography ``H`` (points are column vectors [x, y, 1])."""
    Hm = np.asarray(H, dtype=np.float64)
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    homog = np.c_[xy, np.ones(len(xy))] @ Hm.T
    return homog[:, :2] / homog[:, 2:3]
