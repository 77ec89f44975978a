"""Grid A* on a cost map: optimal, fast (numba kernel), honest about failure.

Cost model (the same as scikit-image's ``MCP_Geometric``, so optimality is checkable
against it): moving from cell a to an 8-neighbour b costs
``step * (cost[a] + cost[b]) / 2`` with ``step`` = 1 (orthogonal) or sqrt(2)
(diagonal). Cells with a non-finite cost (``np.inf``: lethal) are never entered. By
default a diagonal move is also refused when either orthogonal cell beside it is
lethal (no corner cutting); ``corner_cutting=True`` allows it, as ``MCP_Geometric``
does.

The heuristic is the octile (8-connected) or Manhattan (4-connected) distance times
the smallest traversable cost: admissible and consistent. It is inflated by
``1 + 1e-9`` to break ties on f towards the goal (far fewer expansions on
uniform-cost maps), so the exact mode returns a cost within a factor ``1 + 1e-9``
of the optimum, reported as ``bound``. Speed modes:

* weighted A* (``weight = w > 1``): cost <= w * optimal (a-priori bound; holds
  without reopening closed nodes).
* coarse-to-fine (``coarse_factor = f``): A* on an f-times block-averaged grid picks
  a corridor; the fine search runs inside it. There is no a-priori bound; the
  reported ``bound`` is the a-posteriori ``cost / lower_bound`` with the lower bound
  the admissible heuristic at the start. When the corridor holds no path the full
  grid is searched and ``meta["coarse_fallback"]`` says so.

``plan`` never returns None: start/goal inside an obstacle (or off the grid) snap to
the nearest traversable cell within ``snap_radius`` pixels (recorded), otherwise the
result has status ``start_blocked`` / ``goal_blocked``; no path gives
``unreachable``. Paths are (row, col) int arrays, start first; ``trajectory`` is the
same path in Image-1 pixel coordinates (x = col, y = row) via :mod:`scenes.coords`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from baselines import _astar_kernel as _k
from scenes.coords import rc_to_xy
from scenes.errors import DataFormatError
from scenes.records import Status
from scenes.trajectory import Trajectory

#: Heuristic inflation that breaks f ties towards the goal (cost <= (1 + TIE_EPS) * optimal).
TIE_EPS = 1e-9
N_WAYPOINTS = 16

Mode = Literal["exact", "weighted", "coarse_to_fine"]


@dataclass(frozen=True)
class PreparedGrid:
    """A validated cost grid, reusable across many queries (validated once).

    Attributes:
        cost: (H, W) float32/float64 C-contiguous costs (inf = lethal), read-only.
        min_cost: smallest finite cost (the heuristic scale); inf when none is finite.
    """

    cost: NDArray[np.floating]
    min_cost: float

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.cost.shape[0]), int(self.cost.shape[1]))

    @property
    def padded_width(self) -> int:
        return self.shape[1] + 2

    def traversable(self, r: int, c: int) -> bool:
        h, w = self.shape
        return 0 <= r < h and 0 <= c < w and bool(np.isfinite(self.cost[r, c]))


def prepare(cost: ArrayLike | PreparedGrid) -> PreparedGrid:
    """Validate a cost grid once for many queries.

    Args:
        cost: (H, W) float array; finite values >= 0 are traversal costs per cell,
            ``+inf`` marks lethal cells. NaN, negative values and ``-inf`` are errors.
    """
    if isinstance(cost, PreparedGrid):
        return cost
    arr = np.asarray(cost)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise DataFormatError(f"cost grid must be a non-empty (H, W) array, got shape {arr.shape}.")
    if arr.dtype not in (np.float32, np.float64):
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
            raise DataFormatError(f"cost grid must be numeric, got dtype {arr.dtype}.")
        arr = arr.astype(np.float64)
    if (arr.shape[0] + 2) * (arr.shape[1] + 2) >= 2**31:
        raise DataFormatError(f"cost grid {arr.shape} has too many cells for int32 node ids.",
                              fix="tile the map or plan coarse-to-fine on a downsampled grid")
    arr = np.ascontiguousarray(arr)
    nan_at, neg_at, min_cost = _k.scan_costs(arr)
    w = arr.shape[1]
    if nan_at >= 0:
        r, c = divmod(int(nan_at), w)
        raise DataFormatError(f"cost grid has NaN at (row {r}, col {c}).",
                              fix="use np.inf for lethal cells and finite costs >= 0 elsewhere")
    if neg_at >= 0:
        r, c = divmod(int(neg_at), w)
        raise DataFormatError(f"cost grid has a negative value {arr[r, c]} at (row {r}, col {c}).",
                              fix="costs must be >= 0 (np.inf for lethal cells)")
    view = arr.view()
    view.setflags(write=False)
    return PreparedGrid(view, float(min_cost))


@dataclass(frozen=True)
class AStarResult:
    """Outcome of one A* query (never None; failures carry a status and a reason).

    Attributes:
        status: ok / start_blocked / goal_blocked / unreachable (``scenes.records.Status``).
        reason: why it is not ok (None when ok).
        cost: path cost under the move model (inf when not ok).
        path_rc: (M, 2) int64 (row, col) cells, start first; (0, 2) when not ok.
        trajectory: the path as a ``Trajectory`` in pixel coordinates (x = col, y = row),
            None only when status is not ok.
        expanded: nodes expanded (all searches of the query together).
        start_rc, goal_rc: the requested cells.
        start_used_rc, goal_used_rc: the cells searched from/to after snapping (None when
            no traversable cell was found).
        start_snap_px, goal_snap_px: snapping distance in pixels (0 when not snapped).
        mode: "exact", "weighted" or "coarse_to_fine".
        bound: cost <= bound * optimal cost (see ``bound_kind``).
        bound_kind: "a_priori" (guaranteed before the search) or "a_posteriori".
        connectivity: 4 or 8.
        meta: extra provenance (shortcutting, coarse factor, fallback...).
    """

    status: Status
    reason: str | None
    cost: float
    path_rc: NDArray[np.int64]
    trajectory: Trajectory | None
    expanded: int
    start_rc: tuple[int, int]
    goal_rc: tuple[int, int]
    start_used_rc: tuple[int, int] | None
    goal_used_rc: tuple[int, int] | None
    start_snap_px: float = 0.0
    goal_snap_px: float = 0.0
    mode: Mode = "exact"
    bound: float = 1.0 + TIE_EPS
    bound_kind: Literal["a_priori", "a_posteriori"] = "a_priori"
    connectivity: int = 8
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == Status.OK

    def waypoints(self, n: int = N_WAYPOINTS) -> Trajectory | None:
        """The path resampled by arc length to ``n`` waypoints (paper: N = 16); None if not ok."""
        return None if self.trajectory is None else self.trajectory.resampled(n)


def _as_rc(rc: ArrayLike, name: str) -> tuple[int, int]:
    arr = np.asarray(rc)
    if arr.shape != (2,) or not np.all(np.isfinite(arr.astype(np.float64))):
        raise DataFormatError(f"{name} must be a finite (row, col) pair, got {rc!r}.")
    if not np.all(arr.astype(np.float64) == np.round(arr.astype(np.float64))):
        raise DataFormatError(f"{name} must be integer (row, col) indices, got {rc!r}.",
                              fix="convert pixel coordinates with scenes.coords.xy_to_rc")
    return int(arr[0]), int(arr[1])


def snap_to_traversable(grid: PreparedGrid, rc: tuple[int, int],
                        radius: float) -> tuple[tuple[int, int] | None, float]:
    """Nearest traversable cell to ``rc`` within ``radius`` px (Euclidean, ties row-major).

    Returns (cell or None, distance in px). A traversable ``rc`` is returned as is.
    """
    r, c = rc
    if grid.traversable(r, c):
        return (r, c), 0.0
    if radius <= 0:
        return None, math.inf
    h, w = grid.shape
    rad = int(math.floor(radius))
    r0, r1 = max(r - rad, 0), min(r + rad, h - 1)
    c0, c1 = max(c - rad, 0), min(c + rad, w - 1)
    if r0 > r1 or c0 > c1:
        return None, math.inf
    win = grid.cost[r0:r1 + 1, c0:c1 + 1]
    rr, cc = np.nonzero(np.isfinite(win))
    if rr.size == 0:
        return None, math.inf
    d2 = (rr + r0 - r) ** 2 + (cc + c0 - c) ** 2
    i = int(np.argmin(d2))
    d = math.sqrt(float(d2[i]))
    if d > radius:
        return None, math.inf
    return (int(rr[i] + r0), int(cc[i] + c0)), d


def path_cost(cost: ArrayLike, path_rc: ArrayLike) -> float:
    """Cost of an (M, 2) cell path under the move model; inf if it is not a chain of grid moves
    or enters a lethal cell."""
    p = np.asarray(path_rc, dtype=np.int64)
    arr = np.asarray(cost, dtype=np.float64)
    if len(p) == 0:
        return math.inf
    return float(_k.path_cost(arr, np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])))


def _search(grid: PreparedGrid, cost: NDArray[np.floating], s: tuple[int, int],
            t: tuple[int, int], diag: bool, corner_cutting: bool,
            weight: float) -> tuple[float, int, NDArray[np.int64]]:
    """Run the kernel on ``cost`` (grid.cost or a masked copy) with grid's heuristic scale."""
    wp = grid.padded_width
    n = (grid.shape[0] + 2) * wp
    cg = np.empty(2 * n, dtype=np.float64)  # interleaved (cost, g) per padded cell
    _k.fill_cost_g(cost, cg)
    parent = np.empty(n, dtype=np.int32)
    sid = (s[0] + 1) * wp + s[1] + 1
    tid = (t[0] + 1) * wp + t[1] + 1
    scale = 0.0 if not math.isfinite(grid.min_cost) else grid.min_cost
    kernel = _k.astar8 if diag else _k.astar4
    total, expanded = kernel(cg, wp, sid, tid, corner_cutting, scale, weight, parent)
    if not math.isfinite(total):
        return math.inf, int(expanded), np.zeros((0, 2), dtype=np.int64)
    ids = _k.trace_path(parent, sid, tid)
    rows, cols = np.divmod(ids, wp)
    return float(total), int(expanded), np.column_stack([rows - 1, cols - 1]).astype(np.int64)


def _coarse_corridor(grid: PreparedGrid, s: tuple[int, int], t: tuple[int, int], factor: int,
                     diag: bool, corner_cutting: bool) -> tuple[NDArray[np.bool_] | None, int]:
    """Fine-cell corridor mask around the path on a block-averaged grid (None if no coarse path)."""
    h, w = grid.shape
    hc, wc = -(-h // factor), -(-w // factor)
    pad = np.full((hc * factor, wc * factor), np.inf)
    pad[:h, :w] = grid.cost
    blocks = pad.reshape(hc, factor, wc, factor).transpose(0, 2, 1, 3).reshape(hc, wc, -1)
    finite = np.isfinite(blocks)
    inside = np.zeros((hc * factor, wc * factor), dtype=bool)
    inside[:h, :w] = True
    n_inside = inside.reshape(hc, factor, wc, factor).sum(axis=(1, 3))
    frac = finite.sum(axis=2) / n_inside
    mean = np.where(finite, blocks, 0.0).sum(axis=2) / np.maximum(finite.sum(axis=2), 1)
    # A block is passable when at least half of it is; its cost is the mean of its free cells.
    coarse = np.where(frac >= 0.5, mean, np.inf)
    cs, ct = (s[0] // factor, s[1] // factor), (t[0] // factor, t[1] // factor)
    for cell in (cs, ct):  # the endpoints' blocks must be enterable on the coarse grid
        if not np.isfinite(coarse[cell]):
            coarse[cell] = mean[cell] if frac[cell] > 0 else max(grid.min_cost, 0.0)
    cgrid = prepare(coarse)
    cost, expanded, cpath = _search(cgrid, cgrid.cost, cs, ct, diag, corner_cutting, 1.0 + TIE_EPS)
    if not math.isfinite(cost):
        return None, expanded
    keep = np.zeros((hc, wc), dtype=bool)
    keep[cpath[:, 0], cpath[:, 1]] = True
    from scipy.ndimage import binary_dilation

    keep = binary_dilation(keep, structure=np.ones((3, 3), bool), iterations=1)
    fine = np.repeat(np.repeat(keep, factor, axis=0), factor, axis=1)[:h, :w]
    return fine, expanded


def _shortcut(cost: NDArray[np.floating], path_rc: NDArray[np.int64], diag: bool,
              corner_cutting: bool, max_fail: int = 24) -> NDArray[np.int64]:
    arr = np.ascontiguousarray(cost, dtype=np.float64)
    rows, cols = _k.shortcut(arr, np.ascontiguousarray(path_rc[:, 0]),
                             np.ascontiguousarray(path_rc[:, 1]), diag, corner_cutting, max_fail)
    return np.column_stack([rows, cols]).astype(np.int64)


def _trajectory(path_rc: NDArray[np.int64], frame_id: str) -> Trajectory:
    xy = rc_to_xy(path_rc)
    if len(xy) == 1:
        xy = np.vstack([xy, xy])
    return Trajectory(xy, frame_id, "astar")


def _fail(status: Status, reason: str, start: tuple[int, int], goal: tuple[int, int],
          su: tuple[int, int] | None, gu: tuple[int, int] | None, sd: float, gd: float,
          expanded: int, mode: Mode, bound: float, conn: int,
          meta: dict[str, Any]) -> AStarResult:
    return AStarResult(status, reason, math.inf, np.zeros((0, 2), dtype=np.int64), None, expanded,
                       start, goal, su, gu, sd if math.isfinite(sd) else 0.0,
                       gd if math.isfinite(gd) else 0.0, mode, bound, "a_priori", conn, meta)


def plan(cost: ArrayLike | PreparedGrid, start_rc: ArrayLike, goal_rc: ArrayLike, *,
         connectivity: int = 8, snap_radius: float = 5.0, weight: float = 1.0,
         corner_cutting: bool = False, shortcut: bool = False,
         coarse_factor: int | None = None, frame_id: str = "") -> AStarResult:
    """Plan a minimum-cost path from ``start_rc`` to ``goal_rc`` on a cost grid.

    Args:
        cost: (H, W) float32/float64 per-cell costs, ``np.inf`` lethal; or a
            :class:`PreparedGrid` from :func:`prepare` to reuse across queries.
        start_rc, goal_rc: integer (row, col) cells.
        connectivity: 8 (default) or 4.
        snap_radius: pixels within which a blocked/off-grid endpoint snaps to the nearest
            traversable cell (0 disables snapping).
        weight: weighted-A* factor w >= 1 (cost <= w * optimal).
        corner_cutting: allow diagonal moves past lethal orthogonal cells (MCP_Geometric does).
        shortcut: line-of-sight shortcutting of the found path (never increases its cost).
        coarse_factor: block size of the coarse-to-fine mode (None/1 = off).
        frame_id: written into the result trajectory.
    """
    if connectivity not in (4, 8):
        raise DataFormatError(f"connectivity must be 4 or 8, got {connectivity!r}.")
    if not (weight >= 1.0 and math.isfinite(weight)):
        raise DataFormatError(f"weight must be a finite number >= 1, got {weight!r}.")
    if coarse_factor is not None and (int(coarse_factor) != coarse_factor or coarse_factor < 1):
        raise DataFormatError(f"coarse_factor must be a positive integer, got {coarse_factor!r}.")
    grid = prepare(cost)
    start, goal = _as_rc(start_rc, "start_rc"), _as_rc(goal_rc, "goal_rc")
    diag = connectivity == 8
    coarse = coarse_factor is not None and coarse_factor > 1
    mode: Mode = "coarse_to_fine" if coarse else ("weighted" if weight > 1.0 else "exact")
    eff_weight = weight * (1.0 + TIE_EPS)
    bound = eff_weight
    meta: dict[str, Any] = {"corner_cutting": corner_cutting, "weight": weight}
    su, sd = snap_to_traversable(grid, start, snap_radius)
    gu, gd = snap_to_traversable(grid, goal, snap_radius)
    if su is None:
        return _fail(Status.START_BLOCKED,
                     f"start (row {start[0]}, col {start[1]}) is lethal or off the {grid.shape} grid "
                     f"and no traversable cell lies within {snap_radius:g} px",
                     start, goal, su, gu, sd, gd, 0, mode, bound, connectivity, meta)
    if gu is None:
        return _fail(Status.GOAL_BLOCKED,
                     f"goal (row {goal[0]}, col {goal[1]}) is lethal or off the {grid.shape} grid "
                     f"and no traversable cell lies within {snap_radius:g} px",
                     start, goal, su, gu, sd, gd, 0, mode, bound, connectivity, meta)
    expanded = 0
    path: NDArray[np.int64] | None = None
    total = math.inf
    bound_kind: Literal["a_priori", "a_posteriori"] = "a_priori"
    if coarse:
        assert coarse_factor is not None
        meta["coarse_factor"] = int(coarse_factor)
        corridor, exp_c = _coarse_corridor(grid, su, gu, int(coarse_factor), diag, corner_cutting)
        expanded += exp_c
        if corridor is not None:
            corridor[su] = True
            corridor[gu] = True
            masked = np.where(corridor, grid.cost, np.inf).astype(grid.cost.dtype)
            total, exp_f, path = _search(grid, masked, su, gu, diag, corner_cutting, eff_weight)
            expanded += exp_f
        meta["coarse_fallback"] = not math.isfinite(total)
    if not math.isfinite(total):
        total, exp_f, path = _search(grid, grid.cost, su, gu, diag, corner_cutting, eff_weight)
        expanded += exp_f
    if not math.isfinite(total) or path is None or len(path) == 0:
        return _fail(Status.UNREACHABLE,
                     f"no traversable {connectivity}-connected path from (row {su[0]}, col {su[1]}) "
                     f"to (row {gu[0]}, col {gu[1]}) ({expanded} cells expanded)",
                     start, goal, su, gu, sd, gd, expanded, mode, bound, connectivity, meta)
    if coarse and not meta["coarse_fallback"]:
        scale = 0.0 if not math.isfinite(grid.min_cost) else grid.min_cost
        dr, dc = abs(su[0] - gu[0]), abs(su[1] - gu[1])
        lower = scale * ((max(dr, dc) - min(dr, dc)) + math.sqrt(2.0) * min(dr, dc)) if diag \
            else scale * (dr + dc)
        bound = total / lower if lower > 0 else (1.0 if total == 0 else math.inf)
        bound_kind = "a_posteriori"
    if shortcut and len(path) > 2:
        short = _shortcut(grid.cost, path, diag, corner_cutting)
        new_total = path_cost(grid.cost, short)
        meta["shortcut"] = {"cells_before": int(len(path)), "cells_after": int(len(short)),
                            "cost_before": total}
        if new_total <= total * (1.0 + 1e-12):
            path, total = short, new_total
    path.setflags(write=False)
    return AStarResult(Status.OK, None, float(total), path, _trajectory(path, frame_id), expanded,
                       start, goal, su, gu, sd, gd, mode, bound, bound_kind, connectivity, meta)
