"""Alternative PathGuides (indices 2..5) sketched from the true class mask of one frame.

They go to alternative targets in free terrain: a few hand-like control points on a
bent line from start to target, a smooth spline through them, then pushed away from
obstacles along the gradient of the free-space distance field and re-smoothed; the
person of :mod:`synthetic.annotator` then clicks along the sketch. PathGuide 1
(and the operator's command) is drawn by :mod:`synthetic.annotator` itself.
This is deliberately *not* a grid search on a cost map, so an A* planner scored
against these guides is compared with a human-like reference, not with itself.
All coordinates are frame pixels (x right, y down).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d, map_coordinates

from scenes.trajectory import resample_polyline


def free_distance(mask: NDArray[np.uint8]) -> NDArray[np.float32]:
    """(H, W) float32 distance (px) from each pixel to the nearest obstacle (class != 0) or border."""
    free = (mask == 0).astype(np.uint8)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = 0
    return cv2.distanceTransform(free, cv2.DIST_L2, 5)


def sample_field(field: NDArray[np.float32], xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Bilinear samples of an (H, W) field at (N, 2) pixel points (x, y)."""
    return map_coordinates(field, [xy[:, 1], xy[:, 0]], order=1, mode="nearest").astype(np.float64)


def spline_through(ctrl: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """(n, 2) points of a chord-length cubic spline through (K, 2) control points."""
    d = np.hypot(*np.diff(ctrl, axis=0).T)
    keep = np.concatenate([[True], d > 1e-6])
    ctrl = ctrl[keep]
    if len(ctrl) < 3:
        return resample_polyline(ctrl if len(ctrl) >= 2 else np.vstack([ctrl, ctrl]), n)
    u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ctrl, axis=0).T))])
    cs = CubicSpline(u, ctrl, bc_type="natural")
    return cs(np.linspace(0.0, u[-1], n))


def _min_clearance(path: NDArray[np.float64], dist: NDArray[np.float32], clearance_px: float
                   ) -> float:
    """Smallest obstacle distance along ``path`` beyond its first ``3 * clearance_px`` pixels."""
    dense = resample_polyline(path, 128)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    away = s > 3 * clearance_px
    return float(sample_field(dist, dense[away]).min()) if away.any() else 0.0


def _max_turn_deg(path: NDArray[np.float64]) -> float:
    """Largest heading change between consecutive segments of a polyline, degrees."""
    d = np.diff(path, axis=0)
    ang = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs((np.diff(ang) + np.pi) % (2 * np.pi) - np.pi)
    return float(np.rad2deg(turn.max())) if len(turn) else 0.0


def _push_clear(pts: NDArray[np.float64], dist: NDArray[np.float32], gx: NDArray[np.float32],
                gy: NDArray[np.float32], clearance_px: float, iters: int = 80) -> NDArray[np.float64]:
    pts = pts.copy()
    for _ in range(iters):
        d = sample_field(dist, pts)
        bad = d < clearance_px * 1.25
        bad[0] = bad[-1] = False
        if not bad.any():
            break
        g = np.column_stack([sample_field(gx, pts), sample_field(gy, pts)])
        norm = np.linalg.norm(g, axis=1, keepdims=True) + 1e-6
        step = np.clip(clearance_px * 1.3 - d, 0.5, 3.0)[:, None]
        pts[bad] += (g / norm * step)[bad]
        ends = pts[[0, -1]].copy()
        pts = gaussian_filter1d(pts, 2.0, axis=0, mode="nearest")
        pts[[0, -1]] = ends
    return pts


def alternative_guides(mask: NDArray[np.uint8], start_xy: NDArray[np.float64],
                       avoid_xy: list[NDArray[np.float64]], n: int, rng: np.random.Generator, *,
                       clearance_px: float, n_out: int = 16, tries: int = 300
                       ) -> list[NDArray[np.float64]]:
    """Up to ``n`` alternative PathGuides (each (n_out, 2) frame px) from ``start_xy``.

    Targets lie in free terrain at least ``2 * clearance_px`` from any obstacle,
    0.2-0.65 frame widths from the start, in directions at least 30 degrees apart
    from each other and from the targets in ``avoid_xy`` (relaxed to 0.15-0.8 widths
    and 15 degrees when ``tries`` draws found too few). A path is kept only when
    every point of it (densely resampled) keeps ``clearance_px`` from obstacles
    (the start, on the UGV, is exempt for its first few pixels).
    """
    h, w = mask.shape
    dist = free_distance(mask)
    smooth = cv2.GaussianBlur(dist, (0, 0), 2.0)
    gy, gx = np.gradient(smooth)
    taken = [np.arctan2(*(np.asarray(a) - start_xy)[::-1]) for a in avoid_xy]
    out: list[NDArray[np.float64]] = []
    border = max(8.0, 2 * clearance_px)
    # a crowded frame relaxes the spread of targets rather than giving fewer guides
    schedule = [(0.2, 0.65, 30.0)] * tries + [(0.15, 0.8, 15.0)] * tries
    for lo, hi, sep_deg in schedule:
        if len(out) >= n:
            break
        target = np.array([rng.uniform(border, w - 1 - border), rng.uniform(border, h - 1 - border)])
        span = float(np.hypot(*(target - start_xy)))
        if not lo * w <= span <= hi * w:
            continue
        if sample_field(dist, target[None])[0] < 2 * clearance_px:
            continue
        ang = float(np.arctan2(target[1] - start_xy[1], target[0] - start_xy[0]))
        if any(abs((ang - a + np.pi) % (2 * np.pi) - np.pi) < np.deg2rad(sep_deg) for a in taken):
            continue
        normal = np.array([-(target - start_xy)[1], (target - start_xy)[0]]) / span
        best, best_score = None, -np.inf
        for _ in range(6):  # a person routes around what they see: pick the clearest sketch
            k = int(rng.integers(2, 4))
            frac = np.sort(rng.uniform(0.15, 0.85, k))
            bend = rng.normal(0.0, 0.15 * span) * np.sin(np.pi * frac)
            ctrl = np.vstack([start_xy, start_xy + frac[:, None] * (target - start_xy)
                              + bend[:, None] * normal, target])
            cand = spline_through(ctrl, 64)
            score = _min_clearance(cand, dist, clearance_px)
            if score > best_score:
                best, best_score = cand, score
        assert best is not None
        dense = best
        if best_score < clearance_px:
            dense = _push_clear(dense, dist, gx, gy, clearance_px)
        path = resample_polyline(dense, n_out)
        path[0], path[-1] = start_xy, target
        check = resample_polyline(path, max(64, int(span)))
        d_along = sample_field(dist, check)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(check, axis=0).T))])
        away = s > 3 * clearance_px
        if not away.any() or d_along[away].min() < clearance_px:
            continue
        if _max_turn_deg(path) > 25.0:
            continue
        if not np.all((check[:, 0] >= 0) & (check[:, 0] <= w - 1)
                      & (check[:, 1] >= 0) & (check[:, 1] <= h - 1)):
            continue
        out.append(path)
        taken.append(ang)
    return out
