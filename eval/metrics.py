"""Path-similarity metrics between a predicted and a reference trajectory (paper Sec. "Metrics").

Both paths are first resampled by arc length to ``m`` points (default 16, the paper's
N; endpoints kept). Then, with ``P`` and ``R`` the (m, 2) resampled point sets in
Image 1 pixels:

- ADE: ``mean_i ||P_i - R_i||`` (the trajectory distance of Eq. trajectory_distance).
- Mid-ADE: the same mean over the interior points ``i = 1 .. m-2`` only.
- Chamfer: ``0.5 * (mean_a min_b ||P_a - R_b|| + mean_b min_a ||R_b - P_a||)``.
- Hausdorff: ``max(max_a min_b ||P_a - R_b||, max_b min_a ||R_b - P_a||)``.
- FDE: ``||P_{m-1} - R_{m-1}||`` (final displacement; endpoints are kept exactly).
- length ratio: arc length of the prediction over that of the reference (NaN when the
  reference has zero length).

:func:`score_pair` scores one pair (scipy ``cdist`` on the resampled sets);
:func:`score_batch` scores Q pairs at once with a vectorised arc-length resampler and a
(Q, m, m) broadcast distance tensor. Neither scipy nor evo offers a batched, ragged
arc-length resampler or batched Chamfer/Hausdorff, hence the hand-written numpy below.

Scores are per query: the batched code never lets one pair's numbers touch another's
(each path's arc length is summed on its own, segment searches are keyed by path, and
distances are elementwise), so a pair scores the same, bit for bit, alone or in any
batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import cdist

from scenes.errors import DataFormatError
from scenes.trajectory import as_points, cumulative_arclength, resample_polyline

DEFAULT_M = 16
METRICS: tuple[str, ...] = ("ade", "mid_ade", "chamfer", "hausdorff", "fde", "length_ratio")
"""Metric column names, in table order."""


@dataclass(frozen=True)
class PathScores:
    """Scores of one predicted path against one reference (pixels; length_ratio unitless)."""

    ade: float
    mid_ade: float
    chamfer: float
    hausdorff: float
    fde: float
    length_ratio: float

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class BatchScores:
    """Scores of Q pairs; every attribute is a (Q,) float64 array in pixels (length_ratio unitless)."""

    ade: NDArray[np.float64]
    mid_ade: NDArray[np.float64]
    chamfer: NDArray[np.float64]
    hausdorff: NDArray[np.float64]
    fde: NDArray[np.float64]
    length_ratio: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.ade)

    def __getitem__(self, i: int) -> PathScores:
        return PathScores(*(float(getattr(self, f.name)[i]) for f in fields(self)))

    def as_dict(self) -> dict[str, NDArray[np.float64]]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _check_m(m: int) -> int:
    if int(m) != m or m < 3:
        raise DataFormatError(f"m must be an integer >= 3 (Mid-ADE needs an interior point), got {m!r}.",
                              fix="use the paper's m=16")
    return int(m)


def score_pair(pred_xy: ArrayLike, ref_xy: ArrayLike, m: int = DEFAULT_M) -> PathScores:
    """Score one predicted path against one reference.

    Args:
        pred_xy: (N, 2) float waypoints, Image 1 pixels (x right, y down), N >= 2.
        ref_xy: (L, 2) float waypoints of the reference in the same frame, L >= 2.
        m: number of arc-length resampling points (>= 3).

    Returns:
        :class:`PathScores` (pixels).
    """
    m = _check_m(m)
    pred = as_points(pred_xy, name="predicted path", min_points=2)
    ref = as_points(ref_xy, name="reference path", min_points=2)
    p = resample_polyline(pred, m)
    r = resample_polyline(ref, m)
    pointwise = np.hypot(*(p - r).T)
    d = cdist(p, r)
    a_to_b, b_to_a = d.min(axis=1), d.min(axis=0)
    ref_len = float(cumulative_arclength(ref)[-1])
    pred_len = float(cumulative_arclength(pred)[-1])
    return PathScores(
        ade=float(pointwise.mean()),
        mid_ade=float(pointwise[1:-1].mean()),
        chamfer=float(0.5 * (a_to_b.mean() + b_to_a.mean())),
        hausdorff=float(max(a_to_b.max(), b_to_a.max())),
        fde=float(pointwise[-1]),
        length_ratio=pred_len / ref_len if ref_len > 0 else float("nan"),
    )


def _flatten(paths: Sequence[ArrayLike], name: str) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Concatenate ragged (N_q, 2) paths into one (sum N_q, 2) array plus (Q+1,) start offsets."""
    arrays = [np.asarray(p, dtype=np.float64) for p in paths]
    for q, a in enumerate(arrays):
        if a.ndim != 2 or a.shape[1] != 2 or len(a) < 2:
            raise DataFormatError(f"{name} {q} must have shape (N >= 2, 2), got {a.shape}.")
    counts = np.fromiter((len(a) for a in arrays), dtype=np.int64, count=len(arrays))
    offsets = np.concatenate([[0], np.cumsum(counts)])
    flat = np.concatenate(arrays) if arrays else np.zeros((0, 2))
    if not np.all(np.isfinite(flat)):
        bad = int(np.flatnonzero(~np.isfinite(flat).all(axis=1))[0])
        q = int(np.searchsorted(offsets, bad, side="right") - 1)
        raise DataFormatError(f"{name} {q} point {bad - offsets[q]} is not finite: {flat[bad].tolist()}.")
    return flat, offsets


@dataclass(frozen=True)
class _Layout:
    """Q ragged polylines laid end to end: points, offsets and per-path arc lengths.

    Nothing here mixes paths: each path's arc lengths are summed on their own (a
    sequential cumulative sum per path, as :func:`scenes.trajectory.cumulative_arclength`
    does), and the search key pairs a path's index with its own arc length, so a path's
    resampled points do not depend, to the last bit, on the other paths of the batch
    (a cumulative sum shared by the batch let one huge path move every later one).
    """

    flat: NDArray[np.float64]       # (P, 2) all points
    offsets: NDArray[np.int64]      # (Q+1,) start index of each path
    local: NDArray[np.float64]      # (P,) arc length of each point from its path's start
    total: NDArray[np.float64]      # (Q,) path lengths (== local at each path's last point)
    key: NDArray[np.complex128]     # (P,) path index + 1j * local: sorted lexicographically


def _row_cumsum(seg: NDArray[np.float64], starts: NDArray[np.int64], nseg: NDArray[np.int64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-path cumulative sums of ``seg``: path q owns ``seg[starts[q] : starts[q] + nseg[q]]``.

    Returns ``(local, total)``: (P,) with 0 at each path's first point and the running
    sum after it, and (Q,) sums. Paths are grouped by ``nseg`` rounded up to a power of
    two, zero-padded to that width and summed with ``np.cumsum(axis=1)``: sequential
    within a row, so bit-identical to ``np.cumsum`` of the path alone (a trailing
    ``+ 0.0`` changes nothing), and never across rows.
    """
    q_count = len(starts)
    local = np.zeros(int(starts[-1] + nseg[-1] + 1) if q_count else 0)
    total = np.zeros(q_count)
    if q_count == 0:
        return local, total
    width = np.left_shift(1, np.ceil(np.log2(nseg)).astype(np.int64))
    for w in np.unique(width):
        rows = np.flatnonzero(width == w)
        k = np.arange(int(w))
        idx = starts[rows, None] + k[None, :]                    # (R, w) into seg
        inside = k[None, :] < nseg[rows, None]
        vals = np.where(inside, seg[np.minimum(idx, len(seg) - 1)], 0.0)
        cs = np.cumsum(vals, axis=1)
        local[(idx + 1)[inside]] = cs[inside]
        total[rows] = cs[:, -1]
    return local, total


def _layout(paths: Sequence[ArrayLike], name: str = "path") -> _Layout:
    flat, offsets = _flatten(paths, name)
    counts = np.diff(offsets)
    starts = offsets[:-1]
    step = np.diff(flat, axis=0)
    # hypot, not sqrt(dx^2 + dy^2): the squares underflow for tiny segments (scenes uses hypot)
    with np.errstate(over="ignore", invalid="ignore"):  # absurd coordinates: inf, in their own row
        seg = np.hypot(step[:, 0], step[:, 1])  # (P-1,), includes unused cross-path segments
        local, total = _row_cumsum(seg, starts, counts - 1)
    owner = np.repeat(np.arange(len(counts), dtype=np.float64), counts)
    return _Layout(flat, offsets, local, total, _key(owner, local))


def _key(row: NDArray[np.float64], s: NDArray[np.float64]) -> NDArray[np.complex128]:
    """``row + 1j * s``, built part by part (``1j * inf`` would make the real part NaN)."""
    key = np.empty(len(row), dtype=np.complex128)
    key.real, key.imag = row, s
    return key


def _points_at(lay: _Layout, owner: NDArray[np.int64], t_local: NDArray[np.float64]
               ) -> NDArray[np.float64]:
    """(T, 2) points at arc lengths ``t_local`` (T,) along paths ``owner`` (T,).

    The segment of each target is found by one ``searchsorted`` over the keys
    ``path + 1j * arc length`` (numpy orders complex numbers lexicographically), which
    compares a target only with points of its own path.
    """
    starts, ends = lay.offsets[:-1][owner], lay.offsets[1:][owner] - 1
    idx = np.searchsorted(lay.key, _key(owner.astype(np.float64), t_local), side="right") - 1
    idx = np.clip(idx, starts, ends - 1)
    s0 = lay.local[idx]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        seg_len = lay.local[idx + 1] - s0
        w = np.where(seg_len > 0, (t_local - s0) / np.where(seg_len > 0, seg_len, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)[:, None]
        return lay.flat[idx] * (1.0 - w) + lay.flat[idx + 1] * w


def resample_batch(paths: Sequence[ArrayLike], m: int = DEFAULT_M
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Resample Q ragged polylines to ``m`` points equally spaced by arc length, at once.

    Same result as :func:`scenes.trajectory.resample_polyline` per path (endpoints kept
    exactly; a zero-length path becomes ``m`` copies of its first point), computed with
    one ``searchsorted`` over all paths' points keyed by (path, own arc length). Each
    path's result depends on that path alone, bit for bit, whatever else is in
    ``paths`` (its position in the batch included).

    Args:
        paths: Q arrays of shape (N_q, 2), N_q >= 2, pixels.
        m: points per resampled path.

    Returns:
        ``(xy, length)``: (Q, m, 2) float64 resampled points and (Q,) float64 arc lengths.
    """
    lay = _layout(paths)
    q_count = len(lay.total)
    if q_count == 0:
        return np.zeros((0, m, 2)), np.zeros(0)
    with np.errstate(invalid="ignore"):  # inf * 0 for an overflowing path: NaN in its own row
        t_local = (lay.total[:, None] * np.linspace(0.0, 1.0, m)[None, :]).ravel()
    owner = np.repeat(np.arange(q_count), m)
    out = _points_at(lay, owner, t_local).reshape(q_count, m, 2)
    starts, ends = lay.offsets[:-1], lay.offsets[1:] - 1
    out[:, 0] = lay.flat[starts]
    out[:, -1] = np.where((lay.total > 0)[:, None], lay.flat[ends], lay.flat[starts])
    return out, lay.total


def densify_batch(paths: Sequence[ArrayLike], step_px: float = 1.0
                  ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64],
                             NDArray[np.float64]]:
    """Sample Q ragged polylines every ~``step_px`` of arc length (ends included).

    Path q gets ``n_q = max(2, ceil(L_q / step_px) + 1)`` equally spaced points.

    Returns:
        ``(xy, owner, s, length)``: (T, 2) points, (T,) int64 path index of each point,
        (T,) arc length of each point from its path's start (px), (Q,) path lengths.
    """
    if not step_px > 0:
        raise DataFormatError(f"step_px must be > 0, got {step_px!r}.")
    lay = _layout(paths)
    counts = np.maximum(2, np.ceil(lay.total / step_px).astype(np.int64) + 1)
    owner = np.repeat(np.arange(len(counts)), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = np.arange(len(owner)) - np.repeat(first, counts)
    s = lay.total[owner] * k / (counts[owner] - 1)
    return _points_at(lay, owner, s), owner, s, lay.total


def _distance(dx: NDArray[np.float64], dy: NDArray[np.float64]) -> NDArray[np.float64]:
    """``sqrt(dx^2 + dy^2)`` element by element (in place on ``dx``).

    Separate elementwise ufuncs, not ``einsum``: every output element is computed from its
    own inputs by correctly rounded IEEE operations, so it cannot depend on where the pair
    sits in the batch (vectorised and scalar tails of a fused reduction could differ).
    """
    dx *= dx
    dy *= dy
    dx += dy
    return np.sqrt(dx, out=dx)


def _pairwise_scores(p: NDArray[np.float64], r: NDArray[np.float64]
                     ) -> tuple[NDArray[np.float64], ...]:
    pointwise = _distance(p[..., 0] - r[..., 0], p[..., 1] - r[..., 1])          # (Q, m)
    d = _distance(p[:, :, None, 0] - r[:, None, :, 0], p[:, :, None, 1] - r[:, None, :, 1])  # (Q, m, m)
    a_to_b, b_to_a = d.min(axis=2), d.min(axis=1)
    return (pointwise.mean(axis=1), pointwise[:, 1:-1].mean(axis=1),
            0.5 * (a_to_b.mean(axis=1) + b_to_a.mean(axis=1)),
            np.maximum(a_to_b.max(axis=1), b_to_a.max(axis=1)), pointwise[:, -1])


def score_batch(preds: Sequence[ArrayLike], refs: Sequence[ArrayLike], m: int = DEFAULT_M,
                chunk: int = 8192) -> BatchScores:
    """Score Q (prediction, reference) pairs, vectorised.

    Args:
        preds: Q predicted paths, each (N_q, 2) pixels.
        refs: Q reference paths, each (L_q, 2) pixels, in the same frames.
        m: resampling points per path (>= 3).
        chunk: pairs per (chunk, m, m) distance tensor (bounds memory).

    Returns:
        :class:`BatchScores` of (Q,) arrays, equal to :func:`score_pair` per pair up to
        floating-point rounding (``length_ratio`` exactly). Pair q's scores depend on
        ``preds[q]`` and ``refs[q]`` alone, bit for bit: not on the other pairs, their
        number, q's position or ``chunk``. Nothing is checked against a frame here:
        coordinates beyond ~1e154 px overflow to inf in that pair's scores only
        (:mod:`eval.scoring` marks such predictions invalid before they get here).
    """
    m = _check_m(m)
    if len(preds) != len(refs):
        raise DataFormatError(f"{len(preds)} predictions but {len(refs)} references; pairs must align.")
    if len(preds) == 0:  # e.g. every prediction of a method invalid: nothing to score
        empty = np.zeros(0)
        return BatchScores(empty, empty, empty, empty, empty, empty)
    p_all, p_len = resample_batch(preds, m)
    r_all, r_len = resample_batch(refs, m)
    parts: list[tuple[NDArray[np.float64], ...]] = []
    with np.errstate(over="ignore", invalid="ignore"):  # absurd coordinates: inf in their own row
        for lo in range(0, len(p_all), chunk):
            parts.append(_pairwise_scores(p_all[lo:lo + chunk], r_all[lo:lo + chunk]))
    cols = [np.concatenate(c) if parts else np.zeros(0) for c in zip(*parts, strict=True)] \
        if parts else [np.zeros(0)] * 5
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        ratio = np.where(r_len > 0, p_len / np.where(r_len > 0, r_len, 1.0), np.nan)
    ade, mid_ade, chamfer, hausdorff, fde = cols
    return BatchScores(ade, mid_ade, chamfer, hausdorff, fde, ratio)
