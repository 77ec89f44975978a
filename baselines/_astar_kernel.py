"""Numba kernels of the grid A* planner (:mod:`baselines.astar` is the public API).

Written by hand because no maintained library offers what the comparison needs at
once: scikit-image's ``MCP_Geometric`` has the right move-cost model but is an
exhaustive Dijkstra without a goal-directed heuristic, and ``pyastar2d`` is fast but
charges only the destination cell and does not weight diagonals by sqrt(2).

Grid layout: the cost grid is padded with one ring of ``inf`` cells and flattened
(row-major, padded width ``wp = W + 2``), so neighbour lookups need no bounds checks.
Node ids are int32 indices into that flat padded array.

Move cost from cell a to an 8-neighbour b: ``step * (cost[a] + cost[b]) / 2`` with
``step`` 1 or sqrt(2) -- exactly scikit-image's ``MCP_Geometric``. Cells whose cost is
not finite are never entered. The heuristic is the octile (8-connected) or Manhattan
(4-connected) distance times the smallest traversable cost, which never overestimates
and is consistent, so with ``weight == 1`` the first time the goal is popped its
g-score is optimal and no node needs reopening.

The open list is a 4-ary min-heap in one interleaved float64 array (key f, node id;
ids are exact in float64) with lazy deletion: a node may sit in the heap several
times and stale entries are skipped when popped (its g is -1 once closed). Cell cost
and g-score are interleaved in one float64 array, so relaxing a neighbour touches one
cache line and needs no separate open/closed array. Ties on f are broken by the caller
inflating the heuristic by ``1 + 1e-9`` (see :mod:`baselines.astar`), which costs
nothing in the heap and keeps expansions low on uniform-cost maps.

Measured alternatives (CPU time, 1024^2 and 2048^2 random grids): a binary heap on
parallel arrays plus a uint8 state array was ~1.2x slower than this layout; a
lexicographic (f, h) heap key, a radix heap and a bucketed queue were all slower.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SQRT2 = math.sqrt(2.0)


@njit(cache=True, inline="always")
def _heuristic(r: int, c: int, gr: int, gc: int, diag: bool, scale: float) -> float:
    dr = abs(r - gr)
    dc = abs(c - gc)
    if diag:
        if dr > dc:
            return scale * ((dr - dc) + SQRT2 * dc)
        return scale * ((dc - dr) + SQRT2 * dr)
    return scale * (dr + dc)


@njit(cache=True, inline="always")
def _push(heap, size, f, node):  # type: ignore[no-untyped-def]
    """Insert (f, node) into the 4-ary min-heap stored as heap[2i] = f, heap[2i+1] = node."""
    i = size
    while i > 0:
        p = (i - 1) >> 2
        pf = heap[2 * p]
        if f < pf:
            heap[2 * i] = pf
            heap[2 * i + 1] = heap[2 * p + 1]
            i = p
        else:
            break
    heap[2 * i] = f
    heap[2 * i + 1] = node
    return size + 1


@njit(cache=True, inline="always")
def _pop(heap, size):  # type: ignore[no-untyped-def]
    """Remove the root; returns (node, new size). The caller checks size > 0."""
    top = np.int64(heap[1])
    size -= 1
    if size == 0:
        return top, 0
    f = heap[2 * size]
    node = heap[2 * size + 1]
    i = 0
    while True:
        first = 4 * i + 1
        if first >= size:
            break
        best = first
        bf = heap[2 * first]
        last = min(first + 4, size)
        for ch in range(first + 1, last):
            cf = heap[2 * ch]
            if cf < bf:
                best = ch
                bf = cf
        if bf < f:
            heap[2 * i] = bf
            heap[2 * i + 1] = heap[2 * best + 1]
            i = best
        else:
            break
    heap[2 * i] = f
    heap[2 * i + 1] = node
    return top, size


@njit(cache=True, inline="always")
def _astar(cg, wp, start, goal, corner_cutting, hscale, weight, parent, nmoves):  # type: ignore[no-untyped-def]
    """A* on a flat padded grid (inlined into :func:`astar8` / :func:`astar4`, where
    ``nmoves`` is a constant, so the neighbour loop unrolls and its branches fold).

    Args:
        cg: (2*Hp*Wp,) float64, interleaved per padded cell: ``cg[2i]`` the cell cost
            (border = inf), ``cg[2i+1]`` its g-score, ``inf`` on entry (unseen). A cell
            being closed sets its g to -1, so one comparison ``ng < g`` rejects closed
            cells and worse paths alike, and cost and g share a cache line.
        wp: padded width.
        start, goal: padded node ids (both traversable).
        corner_cutting: allow a diagonal move when an orthogonal neighbour is lethal.
        hscale: smallest traversable cost (heuristic scale).
        weight: heuristic inflation w >= 1 (weighted A*; slightly above 1 to break ties).
        parent: (Hp*Wp,) int32 work array, uninitialised (written where g was improved).
        nmoves: 8 (8-connectivity) or 4.

    Returns:
        (path cost or inf, number of expanded nodes). ``parent`` holds the tree.
    """
    diag = nmoves == 8
    offs = np.empty(8, dtype=np.int64)
    drs = np.empty(8, dtype=np.int64)
    dcs = np.empty(8, dtype=np.int64)
    steps = np.empty(8, dtype=np.float64)
    # Orthogonal moves first, then diagonals (index 4..7) with their two side cells.
    ortho_r = (-1, 1, 0, 0)
    ortho_c = (0, 0, -1, 1)
    diag_r = (-1, -1, 1, 1)
    diag_c = (-1, 1, -1, 1)
    for k in range(4):
        drs[k] = ortho_r[k]
        dcs[k] = ortho_c[k]
        steps[k] = 1.0
        drs[4 + k] = diag_r[k]
        dcs[4 + k] = diag_c[k]
        steps[4 + k] = SQRT2
    for k in range(8):
        offs[k] = 2 * (drs[k] * wp + dcs[k])

    gr = goal // wp
    gc = goal - gr * wp
    cap = 1 << 16
    heap = np.empty(2 * cap, dtype=np.float64)
    cg[2 * start + 1] = 0.0
    parent[start] = start
    sr = start // wp
    size = _push(heap, 0, weight * _heuristic(sr, start - sr * wp, gr, gc, diag, hscale),
                 np.float64(start))
    expanded = 0
    while size > 0:
        node, size = _pop(heap, size)
        i2 = 2 * node
        gnode = cg[i2 + 1]
        if gnode < 0.0:
            continue  # stale duplicate of a closed node (lazy deletion)
        expanded += 1
        if node == goal:
            return gnode, expanded
        cg[i2 + 1] = -1.0  # closed
        cnode = cg[i2]
        r = node // wp
        c = node - r * wp
        if size + nmoves >= cap:
            cap *= 2
            grown = np.empty(2 * cap, dtype=np.float64)
            grown[: 2 * size] = heap[: 2 * size]
            heap = grown
        for k in range(nmoves):
            j2 = i2 + offs[k]
            cnb = cg[j2]
            if not cnb < np.inf:
                continue
            ng = gnode + steps[k] * (cnode + cnb) * 0.5
            if not ng < cg[j2 + 1]:
                continue  # closed (g = -1) or no better than the known path
            if k >= 4 and not corner_cutting:
                if not (cg[i2 + 2 * drs[k] * wp] < np.inf and cg[i2 + 2 * dcs[k]] < np.inf):
                    continue
            cg[j2 + 1] = ng
            nb = j2 >> 1
            parent[nb] = node
            h = weight * _heuristic(r + drs[k], c + dcs[k], gr, gc, diag, hscale)
            size = _push(heap, size, ng + h, np.float64(nb))
    return np.inf, expanded


@njit(cache=True)
def astar8(cg, wp, start, goal, corner_cutting, hscale, weight, parent):  # type: ignore[no-untyped-def]
    """8-connected A* (see :func:`_astar`)."""
    return _astar(cg, wp, start, goal, corner_cutting, hscale, weight, parent, 8)


@njit(cache=True)
def astar4(cg, wp, start, goal, corner_cutting, hscale, weight, parent):  # type: ignore[no-untyped-def]
    """4-connected A* (see :func:`_astar`)."""
    return _astar(cg, wp, start, goal, corner_cutting, hscale, weight, parent, 4)


@njit(cache=True)
def trace_path(parent, start, goal):  # type: ignore[no-untyped-def]
    """Node ids from start to goal following ``parent`` (int64 array)."""
    n = 1
    node = goal
    while node != start:
        node = parent[node]
        n += 1
    out = np.empty(n, dtype=np.int64)
    node = goal
    for i in range(n - 1, -1, -1):
        out[i] = node
        node = parent[node]
    return out


@njit(cache=True)
def path_cost(cost, rows, cols):  # type: ignore[no-untyped-def]
    """Cost of a cell path under the move model; inf if a move is not a unit grid move."""
    total = 0.0
    for i in range(len(rows) - 1):
        dr = abs(rows[i + 1] - rows[i])
        dc = abs(cols[i + 1] - cols[i])
        if dr > 1 or dc > 1:
            return np.inf
        step = SQRT2 if (dr == 1 and dc == 1) else (1.0 if dr + dc == 1 else 0.0)
        total += step * (cost[rows[i], cols[i]] + cost[rows[i + 1], cols[i + 1]]) * 0.5
    return total


@njit(cache=True)
def _line_cells(r0, c0, r1, c1, diag, out_r, out_c):  # type: ignore[no-untyped-def]
    """Rasterise the segment into an 8- (Bresenham) or 4-connected cell chain; returns count."""
    dr = abs(r1 - r0)
    dc = abs(c1 - c0)
    sr = 1 if r1 > r0 else -1
    sc = 1 if c1 > c0 else -1
    r = r0
    c = c0
    n = 0
    out_r[n] = r
    out_c[n] = c
    n += 1
    if diag:
        err = dc - dr
        while r != r1 or c != c1:
            e2 = 2 * err
            if e2 > -dr:
                err -= dr
                c += sc
            if e2 < dc:
                err += dc
                r += sr
            out_r[n] = r
            out_c[n] = c
            n += 1
    else:
        ir = 0
        ic = 0
        while ir < dr or ic < dc:
            # Step along the axis whose next crossing comes first.
            if (0.5 + ic) * dr < (0.5 + ir) * dc:
                c += sc
                ic += 1
            else:
                r += sr
                ir += 1
            out_r[n] = r
            out_c[n] = c
            n += 1
    return n


@njit(cache=True)
def _chain_ok_cost(cost, rr, cc, n, corner_cutting):  # type: ignore[no-untyped-def]
    total = 0.0
    for i in range(n):
        if not cost[rr[i], cc[i]] < np.inf:
            return np.inf
    for i in range(n - 1):
        dr = rr[i + 1] - rr[i]
        dc = cc[i + 1] - cc[i]
        if dr != 0 and dc != 0:
            if not corner_cutting:
                if not (cost[rr[i] + dr, cc[i]] < np.inf and cost[rr[i], cc[i] + dc] < np.inf):
                    return np.inf
            total += SQRT2 * (cost[rr[i], cc[i]] + cost[rr[i + 1], cc[i + 1]]) * 0.5
        else:
            total += (cost[rr[i], cc[i]] + cost[rr[i + 1], cc[i + 1]]) * 0.5
    return total


@njit(cache=True)
def shortcut(cost, rows, cols, diag, corner_cutting, max_fail):  # type: ignore[no-untyped-def]
    """Greedy line-of-sight shortcutting that never increases the path cost.

    From each anchor the segment to later path cells is rasterised; the farthest one
    whose chain costs no more than the original sub-path (same move model, lethal
    cells and corner cutting checked) replaces it. The search from an anchor stops
    after ``max_fail`` consecutive failures. Returns (rows, cols) of the new chain.
    """
    m = len(rows)
    # Prefix cost along the original path.
    pref = np.zeros(m, dtype=np.float64)
    for i in range(m - 1):
        dr = abs(rows[i + 1] - rows[i])
        dc = abs(cols[i + 1] - cols[i])
        step = SQRT2 if (dr == 1 and dc == 1) else 1.0
        pref[i + 1] = pref[i] + step * (cost[rows[i], cols[i]] + cost[rows[i + 1], cols[i + 1]]) * 0.5
    buf_r = np.empty(2 * m + 4, dtype=np.int64)
    buf_c = np.empty(2 * m + 4, dtype=np.int64)
    lr = np.empty(2 * m + 4, dtype=np.int64)
    lc = np.empty(2 * m + 4, dtype=np.int64)
    out_r = np.empty(m, dtype=np.int64)
    out_c = np.empty(m, dtype=np.int64)
    nout = 0
    i = 0
    out_r[0] = rows[0]
    out_c[0] = cols[0]
    nout = 1
    while i < m - 1:
        best = i + 1
        best_n = 0
        fails = 0
        for j in range(i + 2, m):
            span = abs(rows[j] - rows[i]) + abs(cols[j] - cols[i]) + 1
            if span > len(lr):
                break
            n = _line_cells(rows[i], cols[i], rows[j], cols[j], diag, lr, lc)
            lc_cost = _chain_ok_cost(cost, lr, lc, n, corner_cutting)
            seg = pref[j] - pref[i]
            if lc_cost <= seg * (1.0 + 1e-12):
                best = j
                best_n = n
                for t in range(n):
                    buf_r[t] = lr[t]
                    buf_c[t] = lc[t]
                fails = 0
            else:
                fails += 1
                if fails >= max_fail:
                    break
        if best_n == 0:
            if nout >= len(out_r):
                out_r = _grow(out_r)
                out_c = _grow(out_c)
            out_r[nout] = rows[i + 1]
            out_c[nout] = cols[i + 1]
            nout += 1
        else:
            for t in range(1, best_n):
                if nout >= len(out_r):
                    out_r = _grow(out_r)
                    out_c = _grow(out_c)
                out_r[nout] = buf_r[t]
                out_c[nout] = buf_c[t]
                nout += 1
        i = best
    return out_r[:nout].copy(), out_c[:nout].copy()


@njit(cache=True)
def _grow(a):  # type: ignore[no-untyped-def]
    b = np.empty(2 * len(a) + 1, dtype=a.dtype)
    b[: len(a)] = a
    return b


@njit(cache=True)
def scan_costs(cost):  # type: ignore[no-untyped-def]
    """One pass over an (H, W) grid: (first NaN flat index or -1, first negative flat index or
    -1, smallest finite value or inf)."""
    h, w = cost.shape
    nan_at = -1
    neg_at = -1
    lo = np.inf
    for r in range(h):
        for c in range(w):
            v = cost[r, c]
            if v != v:
                if nan_at < 0:
                    nan_at = r * w + c
            elif v < 0:
                if neg_at < 0:
                    neg_at = r * w + c
            elif v < lo:
                lo = v
    return nan_at, neg_at, np.float64(lo)


@njit(cache=True)
def fill_cost_g(cost, cg):  # type: ignore[no-untyped-def]
    """Write the interleaved (cost, g = inf) array of the padded grid (inf ring) into ``cg``."""
    h, w = cost.shape
    wp = w + 2
    for i in range((h + 2) * wp):
        cg[2 * i] = np.inf
        cg[2 * i + 1] = np.inf
    for r in range(h):
        base = 2 * ((r + 1) * wp + 1)
        for c in range(w):
            cg[base + 2 * c] = cost[r, c]
