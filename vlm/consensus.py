"""Stochastic consensus and geometric uncertainty over K sampled trajectories.

Pure numpy functions implementing the paper's Method section:

- :func:`trajectory_distance` -- Eq. (trajectory_distance), D_T.
- :func:`medoid_index` -- Eq. (initial_medoid).
- :func:`waypoint_covariance` -- the per-waypoint sample covariance (1 / (K - 1)).
- :func:`normalized_uncertainty` -- Eq. (normalized_uncertainty), u_i.
- :func:`uncertain_regions` / :func:`peak_region` -- maximal contiguous runs of
  u_i > tau and the one holding the peak (input of Prompt 2).

All samples are (K, N, 2) float64 Image 1 pixels; nothing here knows about models.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planning.protocol import UncertainRegion

#: chi^2 quantile with 2 degrees of freedom at 0.95 (= scipy.stats.chi2.ppf(0.95, 2) = -2 ln 0.05).
CHI2_2_095 = 5.991464547107979


def _samples(samples: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(samples, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[2] != 2 or arr.shape[0] < 1 or arr.shape[1] < 2:
        raise ValueError(f"samples must have shape (K >= 1, N >= 2, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("samples contain non-finite coordinates")
    return arr


def trajectory_distance(a: ArrayLike, b: ArrayLike) -> float:
    """D_T (Eq. trajectory_distance): mean Euclidean distance of corresponding waypoints.

    Args:
        a, b: (N, 2) trajectories in the same pixel frame. Returns pixels.
    """
    pa, pb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if pa.shape != pb.shape or pa.ndim != 2 or pa.shape[1] != 2:
        raise ValueError(f"trajectories must both be (N, 2), got {pa.shape} and {pb.shape}")
    return float(np.mean(np.linalg.norm(pa - pb, axis=1)))


def pairwise_distances(samples: ArrayLike) -> NDArray[np.float64]:
    """(K, K) matrix of D_T between all pairs of (K, N, 2) samples (symmetric, zero diagonal)."""
    s = _samples(samples)
    diff = s[:, None, :, :] - s[None, :, :, :]
    return np.linalg.norm(diff, axis=3).mean(axis=2)


def medoid_index(samples: ArrayLike) -> int:
    """k* of Eq. (initial_medoid): the sample with the least mean D_T to the others.

    Ties (within 1e-12 relative, i.e. floating-point noise of the row sums) go to the
    lowest index. A single sample is its own medoid.

    Args:
        samples: (K, N, 2) trajectories.
    """
    s = _samples(samples)
    k = s.shape[0]
    if k == 1:
        return 0
    scores = pairwise_distances(s).sum(axis=1) / (k - 1)
    best = float(scores.min())
    return int(np.flatnonzero(scores <= best + 1e-12 * max(1.0, abs(best)))[0])


def waypoint_covariance(samples: ArrayLike) -> NDArray[np.float64]:
    """(N, 2, 2) sample covariance Sigma_i of each waypoint over K >= 2 samples (1 / (K - 1))."""
    s = _samples(samples)
    k = s.shape[0]
    if k < 2:
        raise ValueError(f"the covariance needs K >= 2 samples, got {k}")
    centred = s - s.mean(axis=0, keepdims=True)
    return np.einsum("kni,knj->nij", centred, centred) / (k - 1)


def normalized_uncertainty(samples: ArrayLike, start: ArrayLike, target: ArrayLike
                           ) -> NDArray[np.float64]:
    """u_i of Eq. (normalized_uncertainty) for each waypoint; (N,) float64.

    u_i = sqrt(chi2_{2,0.95} * lambda_max(Sigma_i)) / ||t - s||, the semi-major axis of
    the 95 % confidence ellipse of waypoint i relative to the start-target distance,
    for interior waypoints i = 2..N-1; the endpoints are fixed and set to 0.

    Args:
        samples: (K >= 2, N, 2) Image 1 pixels.
        start, target: (2,) Image 1 pixels of the query.

    A zero start-target distance gives u_i = inf where the samples disagree and 0
    where they do not (the limit of the ratio).
    """
    cov = waypoint_covariance(samples)
    lam = np.linalg.eigvalsh(cov)[:, -1]
    lam = np.maximum(lam, 0.0)  # eigvalsh can return -1e-17 for a rank-0 covariance
    radius = np.sqrt(CHI2_2_095 * lam)
    dist = float(np.linalg.norm(np.asarray(target, dtype=np.float64) - np.asarray(start, dtype=np.float64)))
    if dist > 0:
        u = radius / dist
    else:
        u = np.where(radius > 0, np.inf, 0.0)
    u[0] = 0.0
    u[-1] = 0.0
    return u


def uncertain_regions(u: ArrayLike, tau: float) -> list[tuple[int, int]]:
    """Maximal contiguous runs of waypoints with u_i > tau, as (first, last) inclusive indices."""
    mask = np.asarray(u, dtype=np.float64) > tau
    if not mask.any():
        return []
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.diff(padded)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def region_box(samples: ArrayLike, first: int, last: int) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) Image 1 box of all samples' waypoints first..last (inclusive)."""
    s = _samples(samples)[:, first:last + 1, :].reshape(-1, 2)
    lo, hi = s.min(axis=0), s.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def peak_region(u: ArrayLike, tau: float, samples: ArrayLike) -> UncertainRegion | None:
    """The region of u_i > tau holding the largest u_i (ties: lowest index), or None.

    Args:
        u: (N,) normalised uncertainty.
        tau: the threshold.
        samples: (K, N, 2) the valid samples (for the region's box).
    """
    uu = np.asarray(u, dtype=np.float64)
    regions = uncertain_regions(uu, tau)
    if not regions:
        return None
    peak = int(np.argmax(uu))
    first, last = next((a, b) for a, b in regions if a <= peak <= b)
    return UncertainRegion(first, last, peak, region_box(samples, first, last), float(uu[peak]))
