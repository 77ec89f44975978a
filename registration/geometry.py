"""Homography helpers with one direction convention.

Convention (docs/ARCHITECTURE.md, "Coordinates"): ``H_ref_from_cur`` is a 3x3 float64 matrix that maps
pixel coordinates (x right, y down, centre of the top-left pixel at (0, 0)) of the
*current* frame into the *reference* frame, acting on column vectors ``[x, y, 1]``::

    xy_ref ~ H_ref_from_cur @ [x_cur, y_cur, 1]

so chains compose right to left with matching inner names::

    H_a_from_c = compose(H_a_from_b, H_b_from_c)   # == H_a_from_b @ H_b_from_c

Every returned matrix is normalised so that ``H[2, 2] == 1`` (when that entry is not
~0), which makes matrices comparable element-wise and JSON output stable.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from scenes.coords import apply_homography


def as_homography(H: ArrayLike, *, name: str = "H") -> NDArray[np.float64]:
    """Validate a 3x3 finite matrix and return it as float64, normalised to ``H[2,2] = 1``."""
    arr = np.array(H, dtype=np.float64)
    if arr.shape != (3, 3):
        raise ValueError(f"{name} must be 3x3, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries: {arr.tolist()}")
    return normalise(arr)


def normalise(H: NDArray[np.float64]) -> NDArray[np.float64]:
    """Scale a homography so that ``H[2, 2] == 1`` (left alone if that entry is ~0)."""
    out = np.asarray(H, dtype=np.float64).copy()
    if abs(out[2, 2]) > 1e-12:
        out /= out[2, 2]
    return out


def compose(*Hs: ArrayLike) -> NDArray[np.float64]:
    """Product ``Hs[0] @ Hs[1] @ ...``: ``compose(H_a_from_b, H_b_from_c) = H_a_from_c``."""
    if not Hs:
        return np.eye(3)
    out = np.eye(3)
    for H in Hs:
        out = out @ np.asarray(H, dtype=np.float64)
    return normalise(out)


def invert(H: ArrayLike) -> NDArray[np.float64]:
    """``invert(H_ref_from_cur) = H_cur_from_ref``."""
    return normalise(np.linalg.inv(np.asarray(H, dtype=np.float64)))


Scale = float | tuple[float, float]


def scaling(s: Scale) -> NDArray[np.float64]:
    """3x3 matrix mapping full-resolution pixels to a grid resized by factor ``s``.

    ``s`` is one factor or ``(sx, sy)`` (``cv2.resize`` rounds the output size, so the
    exact factors are ``new_w / w`` and ``new_h / h``). With the pixel-centre
    convention, resizing maps ``x -> sx * (x + 0.5) - 0.5`` (the half-pixel model of
    ``cv2.resize``).
    """
    sx, sy = (s, s) if isinstance(s, (int, float)) else s
    return np.array([[sx, 0.0, 0.5 * (sx - 1.0)], [0.0, sy, 0.5 * (sy - 1.0)], [0.0, 0.0, 1.0]])


def to_full_resolution(H_work: ArrayLike, s_ref: Scale, s_cur: Scale) -> NDArray[np.float64]:
    """Conjugate a working-resolution homography back to full resolution.

    ``H_full = S_ref^-1 @ H_work @ S_cur`` where ``S`` maps full-resolution pixels to the
    working grid (see :func:`scaling`).
    """
    return compose(np.linalg.inv(scaling(s_ref)), H_work, scaling(s_cur))


def to_working_resolution(H_full: ArrayLike, s_ref: Scale, s_cur: Scale) -> NDArray[np.float64]:
    """Inverse of :func:`to_full_resolution`."""
    return compose(scaling(s_ref), H_full, np.linalg.inv(scaling(s_cur)))


def image_corners(width: int, height: int) -> NDArray[np.float64]:
    """(4, 2) float64 corners of the pixel area (outer pixel edges), clockwise from top-left."""
    return np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5],
                     [-0.5, height - 0.5]])


def corner_error_px(H_a: ArrayLike, H_b: ArrayLike, width: int, height: int) -> float:
    """Mean distance in pixels between the image corners mapped by two homographies.

    Both map the same source frame (``width`` x ``height``) into the same target frame;
    the figure is in target-frame pixels. This is the usual corner error used for
    homography accuracy and cycle consistency.
    """
    c = image_corners(width, height)
    return float(np.mean(np.linalg.norm(apply_homography(H_a, c) - apply_homography(H_b, c), axis=1)))


def cycle_error_px(H_ab: ArrayLike, H_bc: ArrayLike, H_ac: ArrayLike, width: int, height: int) -> float:
    """Cycle-consistency error: corner error of ``H_ab @ H_bc`` against direct ``H_ac``.

    Frame c is ``width`` x ``height``; the error is in frame-a pixels. It is zero for
    exact homographies and grows with independent estimation errors and drift.
    """
    return corner_error_px(compose(H_ab, H_bc), H_ac, width, height)


def _polygon_area(poly: NDArray[np.float64]) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def is_convex_quad(quad: NDArray[np.float64]) -> bool:
    """True when a (4, 2) quadrilateral is strictly convex (no fold, no flip)."""
    d = np.roll(quad, -1, axis=0) - quad
    cross = d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1)
    return bool(np.all(cross > 0) or np.all(cross < 0))


def overlap_fraction(H_ref_from_cur: ArrayLike, ref_size: tuple[int, int],
                     cur_size: tuple[int, int]) -> float:
    """Fraction of the current frame's area that lands inside the reference frame.

    Sizes are (width, height). Returns 0 for a folded or degenerate mapping. Uses
    ``cv2.intersectConvexConvex`` on the mapped corner quadrilateral.
    """
    quad = apply_homography(H_ref_from_cur, image_corners(*cur_size))
    if not np.all(np.isfinite(quad)) or not is_convex_quad(quad):
        return 0.0
    if _polygon_area(quad) < 0:
        quad = quad[::-1]
    ref = image_corners(*ref_size)
    area, _ = cv2.intersectConvexConvex(quad.astype(np.float32), ref.astype(np.float32))
    quad_area = abs(_polygon_area(quad))
    return float(area / quad_area) if quad_area > 0 else 0.0


def local_scales(H: ArrayLike, xy_px: ArrayLike) -> NDArray[np.float64]:
    """Singular values (N, 2) of the Jacobian of ``H`` at points ``xy_px`` (N, 2).

    The Jacobian of a homography at a point is its local affine approximation; its
    singular values are the local scale factors (both ~1 for consecutive nadir frames
    at constant altitude).
    """
    Hm = np.asarray(H, dtype=np.float64)
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    homog = np.c_[xy, np.ones(len(xy))] @ Hm.T
    w = homog[:, 2]
    u = homog[:, :2] / w[:, None]
    # d(u)/d(x) = (H[:2,:2] - u * H[2,:2]) / w
    J = (Hm[None, :2, :2] - u[:, :, None] * Hm[None, 2:3, :2]) / w[:, None, None]
    return np.linalg.svd(J, compute_uv=False)


def overlap_grid(H_ref_from_cur: ArrayLike, ref_size: tuple[int, int], cur_size: tuple[int, int],
                 n: int = 16) -> NDArray[np.float64]:
    """(K, 2) points of an ``n`` x ``n`` grid over the current frame that map inside the reference."""
    w, h = cur_size
    gx, gy = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    mapped = apply_homography(H_ref_from_cur, pts)
    rw, rh = ref_size
    inside = (mapped[:, 0] >= 0) & (mapped[:, 0] <= rw - 1) & (mapped[:, 1] >= 0) & (mapped[:, 1] <= rh - 1)
    return pts[inside]


def cycle_error_overlap_px(H_ab: ArrayLike, H_bc: ArrayLike, H_ac: ArrayLike,
                           size_a: tuple[int, int], size_c: tuple[int, int], n: int = 16) -> float:
    """Cycle-consistency error over the region of frame c that frame a sees.

    Like :func:`cycle_error_px` but averaged over a grid of frame-c points that the
    direct ``H_ac`` maps inside frame a (sizes are (width, height)), so a pair with
    small overlap is judged where it is observed rather than at extrapolated corners.
    Returns NaN when the frames do not overlap.
    """
    pts = overlap_grid(H_ac, size_a, size_c, n)
    if len(pts) == 0:
        return float("nan")
    d = apply_homography(compose(H_ab, H_bc), pts) - apply_homography(H_ac, pts)
    return float(np.mean(np.linalg.norm(d, axis=1)))
