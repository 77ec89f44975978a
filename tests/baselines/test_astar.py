"""Grid A*: known answers, optimality against MCP_Geometric / scipy Dijkstra, statuses, modes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from skimage.graph import MCP_Geometric

from baselines.astar import TIE_EPS, path_cost, plan, prepare
from scenes.errors import DataFormatError
from scenes.records import Status

SQ2 = math.sqrt(2.0)


def _random_grid(rng: np.random.Generator, h: int, w: int, p_lethal: float) -> np.ndarray:
    cost = rng.uniform(1.0, 10.0, size=(h, w))
    cost[rng.random((h, w)) < p_lethal] = np.inf
    return cost


def _mcp_cost(cost: np.ndarray, s: tuple[int, int], t: tuple[int, int]) -> float:
    mcp = MCP_Geometric(cost, fully_connected=True)
    cum, _ = mcp.find_costs([s], [t])
    return float(cum[t])


def _dijkstra_cost(cost: np.ndarray, s: tuple[int, int], t: tuple[int, int], *, diag: bool,
                   corner_cutting: bool) -> float:
    """Reference: scipy Dijkstra on the explicit grid graph with the same move rules."""
    h, w = cost.shape
    free = np.isfinite(cost)
    rows, cols, vals = [], [], []
    moves = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    if diag:
        moves += [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    for dr, dc in moves:
        for r in range(h):
            for c in range(w):
                r2, c2 = r + dr, c + dc
                if not (0 <= r2 < h and 0 <= c2 < w) or not (free[r, c] and free[r2, c2]):
                    continue
                if dr and dc and not corner_cutting and not (free[r + dr, c] and free[r, c + dc]):
                    continue
                step = SQ2 if (dr and dc) else 1.0
                rows.append(r * w + c)
                cols.append(r2 * w + c2)
                vals.append(step * (cost[r, c] + cost[r2, c2]) / 2)
    g = coo_matrix((vals, (rows, cols)), shape=(h * w, h * w)).tocsr()
    d = dijkstra(g, indices=s[0] * w + s[1])
    return float(d[t[0] * w + t[1]])


def _check_path(cost: np.ndarray, res, s, t, *, diag: bool = True, corner_cutting: bool = False):
    p = res.path_rc
    assert p.dtype == np.int64 and p.ndim == 2 and p.shape[1] == 2
    assert tuple(p[0]) == s and tuple(p[-1]) == t
    steps = np.abs(np.diff(p, axis=0))
    assert np.all(steps.max(axis=1) == 1), "path must move one cell at a time"
    if not diag:
        assert np.all(steps.sum(axis=1) == 1)
    assert np.all(np.isfinite(cost[p[:, 0], p[:, 1]])), "path enters a lethal cell"
    if not corner_cutting:
        for (r0, c0), (r1, c1) in zip(p[:-1], p[1:], strict=True):
            if r0 != r1 and c0 != c1:
                assert np.isfinite(cost[r1, c0]) and np.isfinite(cost[r0, c1]), "corner cut"
    assert res.cost == pytest.approx(path_cost(cost, p), rel=1e-12)


# ------------------------------------------------------------------ known answers


def test_hand_computed_straight_and_diagonal():
    cost = np.array([[1.0, 2.0, 3.0],
                     [1.0, 1.0, 1.0],
                     [4.0, 1.0, 1.0]])
    res = plan(cost, (0, 0), (0, 2))
    # Best: down (1), right (1), right (1), up-right... enumerate: (0,0)->(1,1) diag sqrt2*(1+1)/2,
    # (1,1)->(0,2) diag sqrt2*(1+3)/2 = total 3*sqrt2 = 4.243; straight row: (1+2)/2+(2+3)/2 = 4.0.
    assert res.status == Status.OK
    assert res.cost == pytest.approx(4.0, rel=1e-9)
    assert res.path_rc.tolist() == [[0, 0], [0, 1], [0, 2]]
    assert res.trajectory is not None
    assert res.trajectory.xy_px.tolist() == [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]  # x = col


def test_inf_cells_force_a_detour():
    cost = np.ones((3, 3))
    cost[0, 1] = np.inf
    cost[1, 1] = np.inf
    res = plan(cost, (0, 0), (0, 2))
    # Around the wall through row 2 without corner cutting: (0,0)(1,0)(2,0)->(2,1)->(2,2)(1,2)(0,2):
    # orthogonal only = 6 moves of cost 1; a diagonal (1,0)->(2,1) would cut past (1,1).
    assert res.cost == pytest.approx(6.0, rel=1e-9)
    _check_path(cost, res, (0, 0), (0, 2))
    cut = plan(cost, (0, 0), (0, 2), corner_cutting=True)
    assert cut.cost == pytest.approx(2.0 + 2 * SQ2, rel=1e-9)  # as MCP_Geometric
    assert cut.cost == pytest.approx(_mcp_cost(cost, (0, 0), (0, 2)), rel=1e-9)


def test_no_corner_cutting_between_diagonal_obstacles():
    cost = np.ones((2, 2))
    cost[0, 1] = np.inf
    cost[1, 0] = np.inf
    res = plan(cost, (0, 0), (1, 1))
    assert res.status == Status.UNREACHABLE and "no traversable" in res.reason
    assert res.path_rc.shape == (0, 2) and res.trajectory is None and math.isinf(res.cost)
    assert plan(cost, (0, 0), (1, 1), corner_cutting=True).cost == pytest.approx(SQ2)


def test_start_equals_goal():
    res = plan(np.ones((4, 4)), (2, 1), (2, 1))
    assert res.ok and res.cost == 0.0 and res.path_rc.tolist() == [[2, 1]]
    assert res.waypoints(16).xy_px.shape == (16, 2)


# ------------------------------------------------------------------ optimality


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("shape", [(17, 23), (40, 40)])
def test_cost_equals_mcp_geometric(seed: int, shape: tuple[int, int]):
    rng = np.random.default_rng(seed)
    cost = _random_grid(rng, *shape, p_lethal=0.2)
    s, t = (0, 0), (shape[0] - 1, shape[1] - 1)
    cost[s] = cost[t] = 1.0
    ref = _mcp_cost(cost, s, t)
    res = plan(cost, s, t, corner_cutting=True)
    if math.isinf(ref):
        assert res.status == Status.UNREACHABLE
    else:
        assert res.ok
        assert res.cost == pytest.approx(ref, rel=1e-6)
        assert res.cost <= ref * (1 + TIE_EPS) + 1e-9
        _check_path(cost, res, s, t, corner_cutting=True)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("connectivity", [4, 8])
def test_cost_equals_dijkstra_without_corner_cutting(seed: int, connectivity: int):
    rng = np.random.default_rng(100 + seed)
    cost = _random_grid(rng, 15, 19, p_lethal=0.25)
    s, t = (1, 2), (13, 17)
    cost[s] = cost[t] = 2.0
    diag = connectivity == 8
    ref = _dijkstra_cost(cost, s, t, diag=diag, corner_cutting=False)
    res = plan(cost, s, t, connectivity=connectivity)
    if math.isinf(ref):
        assert res.status == Status.UNREACHABLE
    else:
        assert res.cost == pytest.approx(ref, rel=1e-6)
        _check_path(cost, res, s, t, diag=diag)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(h=st.integers(1, 12), w=st.integers(1, 12), seed=st.integers(0, 2**31 - 1),
       p=st.floats(0.0, 0.6), float32=st.booleans())
def test_property_optimal_connected_or_unreachable(h, w, seed, p, float32):
    rng = np.random.default_rng(seed)
    cost = _random_grid(rng, h, w, p)
    s = (int(rng.integers(h)), int(rng.integers(w)))
    t = (int(rng.integers(h)), int(rng.integers(w)))
    cost[s] = cost[t] = 1.5
    if float32:
        cost = cost.astype(np.float32)
    res = plan(cost, s, t, corner_cutting=True, snap_radius=0)
    ref = _mcp_cost(cost.astype(np.float64), s, t)
    if math.isinf(ref):
        assert res.status == Status.UNREACHABLE and res.reason
    else:
        assert res.ok
        assert res.cost == pytest.approx(ref, rel=1e-6, abs=1e-9)
        _check_path(cost.astype(np.float64), res, s, t, corner_cutting=True)


# ------------------------------------------------------------------ statuses and snapping


def test_snapping_and_blocked_statuses():
    cost = np.ones((10, 10))
    cost[:, 4:7] = np.inf  # a wall splitting the grid into columns 0-3 and 7-9
    res = plan(cost, (5, 5), (5, 0), snap_radius=2.0)
    # (5, 3) and (5, 7) are both 2 px away; ties go to the first in row-major order.
    assert res.ok and res.start_used_rc == (5, 3) and res.start_snap_px == pytest.approx(2.0)
    assert res.start_rc == (5, 5) and tuple(res.path_rc[0]) == (5, 3)
    blocked = plan(cost, (5, 5), (5, 0), snap_radius=1.0)
    assert blocked.status == Status.START_BLOCKED and "within 1 px" in blocked.reason
    assert blocked.trajectory is None and blocked.path_rc.shape == (0, 2)
    goal = plan(cost, (5, 0), (2, 5), snap_radius=0)
    assert goal.status == Status.GOAL_BLOCKED and goal.start_used_rc == (5, 0)
    split = plan(cost, (5, 0), (5, 9))
    assert split.status == Status.UNREACHABLE and split.expanded == 40  # the left component
    off = plan(cost, (-2, 0), (5, 0), snap_radius=3)
    assert off.ok and off.start_used_rc == (0, 0) and off.start_snap_px == pytest.approx(2.0)


def test_snap_picks_nearest_traversable_cell():
    cost = np.full((9, 9), np.inf)
    cost[4, 7] = 1.0  # distance 3 from the centre
    cost[1, 4] = 1.0  # distance 3 as well, earlier in row-major order
    cost[6, 6] = 1.0  # distance sqrt(8) ~ 2.83: the nearest
    res = plan(cost, (4, 4), (6, 6), snap_radius=3.0)
    assert res.start_used_rc == (6, 6) and res.start_snap_px == pytest.approx(math.sqrt(8))


def test_four_connectivity_uses_orthogonal_moves_only():
    cost = np.ones((6, 6))
    res = plan(cost, (0, 0), (5, 5), connectivity=4)
    assert res.cost == pytest.approx(10.0) and len(res.path_rc) == 11
    _check_path(cost, res, (0, 0), (5, 5), diag=False)


def test_invalid_inputs_raise_clear_errors():
    with pytest.raises(DataFormatError, match="NaN"):
        plan(np.array([[1.0, np.nan]]), (0, 0), (0, 1))
    with pytest.raises(DataFormatError, match="negative"):
        plan(np.array([[1.0, -1.0]]), (0, 0), (0, 1))
    with pytest.raises(DataFormatError, match="connectivity"):
        plan(np.ones((2, 2)), (0, 0), (1, 1), connectivity=6)
    with pytest.raises(DataFormatError, match="weight"):
        plan(np.ones((2, 2)), (0, 0), (1, 1), weight=0.5)
    with pytest.raises(DataFormatError, match="integer"):
        plan(np.ones((2, 2)), (0.5, 0), (1, 1))


# ------------------------------------------------------------------ speed modes


@pytest.mark.parametrize("weight", [1.2, 2.0, 5.0])
def test_weighted_bound_holds(weight: float):
    rng = np.random.default_rng(7)
    for _ in range(5):
        cost = _random_grid(rng, 60, 60, 0.15)
        cost[0, 0] = cost[-1, -1] = 1.0
        exact = plan(cost, (0, 0), (59, 59))
        fast = plan(cost, (0, 0), (59, 59), weight=weight)
        if not exact.ok:
            assert fast.status == Status.UNREACHABLE
            continue
        assert fast.mode == "weighted" and fast.bound_kind == "a_priori"
        assert fast.bound == pytest.approx(weight, rel=1e-6)
        assert exact.cost <= fast.cost * (1 + 1e-9) <= fast.bound * exact.cost * (1 + 1e-9)
        _check_path(cost, fast, (0, 0), (59, 59))


def test_coarse_to_fine_reports_a_posteriori_bound():
    rng = np.random.default_rng(3)
    cost = _random_grid(rng, 120, 100, 0.1)
    cost[0, 0] = cost[-1, -1] = 1.0
    exact = plan(cost, (0, 0), (119, 99))
    c2f = plan(cost, (0, 0), (119, 99), coarse_factor=8)
    assert c2f.ok and c2f.mode == "coarse_to_fine"
    assert c2f.cost >= exact.cost * (1 - 1e-9)
    if not c2f.meta["coarse_fallback"]:
        assert c2f.bound_kind == "a_posteriori"
        assert c2f.cost <= c2f.bound * exact.cost * (1 + 1e-9)
    _check_path(cost, c2f, (0, 0), (119, 99))


@pytest.mark.parametrize("seed", range(4))
def test_shortcutting_never_increases_cost(seed: int):
    rng = np.random.default_rng(seed)
    # Few cost levels: many equal-cost paths, so shortcutting has room to straighten.
    cost = rng.choice([1.0, 1.0, 1.0, 2.0], size=(50, 50))
    cost[rng.random((50, 50)) < 0.1] = np.inf
    cost[0, 0] = cost[-1, -1] = 1.0
    for conn in (4, 8):
        base = plan(cost, (0, 0), (49, 49), connectivity=conn)
        short = plan(cost, (0, 0), (49, 49), connectivity=conn, shortcut=True)
        assert base.status == short.status
        if base.ok:
            assert short.cost <= base.cost * (1 + 1e-9)
            assert short.cost == pytest.approx(path_cost(cost, short.path_rc), rel=1e-12)
            _check_path(cost, short, (0, 0), (49, 49), diag=conn == 8)


def test_waypoints_resampled_to_16():
    res = plan(np.ones((30, 40)), (0, 0), (29, 39))
    wp = res.waypoints()
    assert wp is not None and wp.xy_px.shape == (16, 2)
    assert wp.xy_px[0].tolist() == [0.0, 0.0] and wp.xy_px[-1].tolist() == [39.0, 29.0]


def test_prepared_grid_reused_across_queries():
    rng = np.random.default_rng(11)
    cost = _random_grid(rng, 30, 30, 0.1).astype(np.float32)
    for s, t in [((0, 0), (29, 29)), ((5, 3), (20, 25)), ((29, 0), (0, 29))]:
        cost[s] = cost[t] = 1.0
    grid = prepare(cost)
    for s, t in [((0, 0), (29, 29)), ((5, 3), (20, 25)), ((29, 0), (0, 29))]:
        assert plan(grid, s, t).cost == pytest.approx(plan(cost, s, t).cost, rel=1e-12)
