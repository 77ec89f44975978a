"""Quality of one registered pair: the ok / weak / failed verdict with its reason.

The checks, in order (thresholds in :class:`registration.config.QualityThresholds`):

failed
    * the matrix is not finite or its mapped image corners fold (non-convex quad);
    * a local scale factor of the mapping (singular values of its Jacobian on a grid
      over the part of the current frame that lands in the reference) lies outside
      ``[min_scale, max_scale]``, or the ratio of the two factors exceeds
      ``max_anisotropy`` (nadir frames at similar altitude are close to a similarity).
      The figures are taken where the pair is observed: at far corners outside the
      overlap a tilted camera's homography legitimately extrapolates to large scales
      (Seneca's fixed wing has no gimbal);
    * a corner moves further than ``max_corner_shift_frac`` image diagonals;
    * the overlap (fraction of the current frame inside the reference) is below
      ``min_overlap_failed``;
    * fewer than ``min_inliers_failed`` inliers, or inlier RMSE above ``max_rmse_failed_px``.

weak
    * fewer than ``min_inliers_ok`` inliers, inlier ratio below ``min_inlier_ratio_ok``,
      RMSE above ``max_rmse_ok_px``, overlap below ``min_overlap_ok``, or the inliers'
      convex hull covers less than ``min_coverage_ok`` of the overlap (a homography
      fitted to one corner extrapolates badly).

Every reason lists all the checks that fired with their values, so a user can see
which threshold to change.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from registration.config import QualityThresholds
from registration.geometry import (
    image_corners,
    is_convex_quad,
    local_scales,
    overlap_fraction,
    overlap_grid,
)
from scenes.coords import apply_homography


class PairStatus(StrEnum):
    """Verdict on one registered pair."""

    OK = "ok"
    WEAK = "weak"
    FAILED = "failed"

    @property
    def rank(self) -> int:
        """2 ok, 1 weak, 0 failed: which of two attempts at a pair is the better."""
        return _RANK[self.value]


_RANK = {"ok": 2, "weak": 1, "failed": 0}


@dataclass(frozen=True)
class GeometryCheck:
    """Plausibility figures of a full-resolution homography.

    Attributes:
        overlap: fraction of the current frame's area that lands inside the reference.
        scale_min, scale_max: extreme local scale factors (singular values of the
            Jacobian on a 9 x 9 grid over the overlap; the four corners and the centre
            of the current frame when fewer than 4 grid points overlap).
        anisotropy: largest ratio of the two local scale factors.
        max_corner_shift_frac: largest corner displacement / image diagonal.
        problems: failure reasons (empty when plausible).
    """

    overlap: float
    scale_min: float
    scale_max: float
    anisotropy: float
    max_corner_shift_frac: float
    problems: tuple[str, ...]


def check_geometry(H_ref_from_cur: NDArray[np.float64], ref_size: tuple[int, int],
                   cur_size: tuple[int, int], thr: QualityThresholds) -> GeometryCheck:
    """Sanity checks on a homography between frames of (width, height) ``ref_size`` / ``cur_size``."""
    if not np.all(np.isfinite(H_ref_from_cur)) or abs(np.linalg.det(H_ref_from_cur)) < 1e-12:
        return GeometryCheck(0.0, 0.0, 0.0, np.inf, np.inf, ("homography is singular or not finite",))
    w, h = cur_size
    corners = image_corners(w, h)
    mapped = apply_homography(H_ref_from_cur, corners)
    problems: list[str] = []
    if not np.all(np.isfinite(mapped)) or not is_convex_quad(mapped):
        return GeometryCheck(0.0, 0.0, 0.0, np.inf, np.inf, ("mapped frame corners fold over (not a convex quad)",))
    # the plane at infinity must not cross the frame: w > 0 at every corner
    homog = np.c_[corners, np.ones(4)] @ H_ref_from_cur.T
    if not (np.all(homog[:, 2] > 0) or np.all(homog[:, 2] < 0)):
        problems.append("horizon line crosses the frame")
    probe = overlap_grid(H_ref_from_cur, ref_size, cur_size, 9)
    if len(probe) < 4:
        probe = np.vstack([corners, [[(w - 1) / 2, (h - 1) / 2]]])
    sv = local_scales(H_ref_from_cur, probe)
    smin, smax = float(sv.min()), float(sv.max())
    aniso = float(np.max(sv[:, 0] / np.maximum(sv[:, 1], 1e-12)))
    if smin < thr.min_scale or smax > thr.max_scale:
        problems.append(f"local scale {smin:.2f}..{smax:.2f} outside [{thr.min_scale}, {thr.max_scale}]")
    if aniso > thr.max_anisotropy:
        problems.append(f"anisotropy {aniso:.2f} > {thr.max_anisotropy}")
    diag = float(np.hypot(w, h))
    shift = float(np.max(np.linalg.norm(mapped - corners, axis=1)) / diag)
    if shift > thr.max_corner_shift_frac:
        problems.append(f"corner shift {shift:.2f} diagonals > {thr.max_corner_shift_frac}")
    overlap = overlap_fraction(H_ref_from_cur, ref_size, cur_size)
    if overlap < thr.min_overlap_failed:
        problems.append(f"overlap {overlap:.2f} < {thr.min_overlap_failed}")
    return GeometryCheck(overlap, smin, smax, aniso, shift, tuple(problems))


def judge(*, n_inliers: int, n_matches: int, rmse_work_px: float, coverage: float,
          geometry: GeometryCheck, thr: QualityThresholds) -> tuple[PairStatus, str]:
    """Verdict and reason from the figures of one estimated pair (see module docstring)."""
    failed = list(geometry.problems)
    if n_inliers < thr.min_inliers_failed:
        failed.append(f"{n_inliers} inliers < {thr.min_inliers_failed}")
    if rmse_work_px > thr.max_rmse_failed_px:
        failed.append(f"inlier RMSE {rmse_work_px:.2f} working px > {thr.max_rmse_failed_px}")
    if failed:
        return PairStatus.FAILED, "; ".join(failed)
    weak = []
    ratio = n_inliers / n_matches if n_matches else 0.0
    if n_inliers < thr.min_inliers_ok:
        weak.append(f"{n_inliers} inliers < {thr.min_inliers_ok}")
    if ratio < thr.min_inlier_ratio_ok:
        weak.append(f"inlier ratio {ratio:.2f} < {thr.min_inlier_ratio_ok}")
    if rmse_work_px > thr.max_rmse_ok_px:
        weak.append(f"inlier RMSE {rmse_work_px:.2f} working px > {thr.max_rmse_ok_px}")
    if geometry.overlap < thr.min_overlap_ok:
        weak.append(f"overlap {geometry.overlap:.2f} < {thr.min_overlap_ok}")
    if coverage < thr.min_coverage_ok:
        weak.append(f"inliers cover {coverage:.2f} of the overlap < {thr.min_coverage_ok}")
    if weak:
        return PairStatus.WEAK, "; ".join(weak)
    return PairStatus.OK, ""
