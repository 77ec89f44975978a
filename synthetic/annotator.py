"""Annotators who draw like people: a PathGuide from one frame, in that frame's pixels.

A person annotating a UAV frame sees the UGV, the trail and the obstacles of *that*
frame and clicks a route to a target; nothing here looks at the future track. The
model, per :class:`AnnotatorStyle`:

1. **endpoint slop**: the last click lands near the intended target, off by
   ``endpoint_slop_m`` (Gaussian), the first near the UGV, off by ``START_SLOP`` of that
   (the robot is in plain view); a click on an obstacle is clicked again;
2. **preference for trails**: the intended route blends the straight line with the
   trail's centreline between the two ends (``trail_preference`` 0..1);
3. **choice around obstacles**: where the route comes within ``clearance`` of an
   obstacle of the frame's class mask it is pushed round it, on the clearer side, or
   with probability ``other_side_prob`` round the other side when there is room;
4. **click spacing and tremor**: the route is clicked every ``click_spacing_m`` with a
   hand tremor of ``tremor_m`` per click;
5. **corner cutting**: every interior click is pulled towards the chord of its
   neighbours by ``corner_cut`` (0..1), and a chord-length spline joins the clicks.

Sizes are metres on the ground, converted with the frame's ground sample distance.
Written by hand: no library models people drawing routes; the geometry underneath is
OpenCV's distance transform and SciPy's splines (:mod:`synthetic.guides`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from scenes.errors import ConfigError
from scenes.trajectory import resample_polyline
from synthetic.guides import free_distance, sample_field, spline_through


@dataclass(frozen=True)
class AnnotatorStyle:
    """How one kind of person draws a PathGuide (sizes in metres on the ground)."""

    name: str = "careful"
    weight: float = 1.0
    """How often this style draws, relative to the others."""
    click_spacing_m: float = 1.2
    tremor_m: float = 0.08
    corner_cut: float = 0.15
    trail_preference: float = 0.9
    endpoint_slop_m: float = 0.15
    other_side_prob: float = 0.05
    distance_guess_sd: float = 0.1
    """Relative error of the person's guess of how far the UGV gets in the horizon."""

    def __post_init__(self) -> None:
        for key, lo, hi in (("weight", 0.0, np.inf), ("click_spacing_m", 1e-3, np.inf), ("tremor_m", 0.0, np.inf),
                            ("corner_cut", 0.0, 1.0), ("trail_preference", 0.0, 1.0),
                            ("endpoint_slop_m", 0.0, np.inf), ("other_side_prob", 0.0, 1.0),
                            ("distance_guess_sd", 0.0, 1.0)):
            v = getattr(self, key)
            if not (lo <= v <= hi):
                raise ConfigError(f"{v!r} must be in [{lo}, {hi}].", key=key)


#: Three people of a labelling team: a careful one, a quick one, one who takes shortcuts.
DEFAULT_STYLES: tuple[AnnotatorStyle, ...] = (
    AnnotatorStyle("careful", 1.0, click_spacing_m=1.0, tremor_m=0.1, corner_cut=0.1,
                   trail_preference=0.95, endpoint_slop_m=0.3, other_side_prob=0.05, distance_guess_sd=0.15),
    AnnotatorStyle("quick", 1.0, click_spacing_m=3.5, tremor_m=0.45, corner_cut=0.45,
                   trail_preference=0.6, endpoint_slop_m=0.9, other_side_prob=0.15, distance_guess_sd=0.25),
    AnnotatorStyle("shortcut", 1.0, click_spacing_m=5.0, tremor_m=0.3, corner_cut=0.6,
                   trail_preference=0.1, endpoint_slop_m=0.7, other_side_prob=0.3, distance_guess_sd=0.3),
)

#: The operator who commands the UGV: clicks a rough route every few metres, between the trail
#: and the straight line to the goal.
OPERATOR_STYLE = AnnotatorStyle("operator", 1.0, click_spacing_m=3.0, tremor_m=0.5, corner_cut=0.3,
                                trail_preference=0.4, endpoint_slop_m=0.3, other_side_prob=0.2,
                                distance_guess_sd=0.0)


#: The first click (on the UGV, a visible object) lands this much closer than the last.
START_SLOP = 0.5


def pick_style(styles: tuple[AnnotatorStyle, ...], rng: np.random.Generator) -> AnnotatorStyle:
    w = np.array([s.weight for s in styles], dtype=np.float64)
    return styles[int(rng.choice(len(styles), p=w / w.sum()))]


def _segment_between(polyline: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
                     ) -> NDArray[np.float64]:
    """The part of ``polyline`` (K, 2) between its vertices nearest to ``a`` and ``b``, a to b."""
    ia = int(np.argmin(np.hypot(*(polyline - a).T)))
    ib = int(np.argmin(np.hypot(*(polyline - b).T)))
    seg = polyline[min(ia, ib):max(ia, ib) + 1]
    return seg if ia <= ib else seg[::-1]


def intended_route(start: NDArray[np.float64], target: NDArray[np.float64],
                   trail_xy: NDArray[np.float64] | None, preference: float, n: int = 96
                   ) -> NDArray[np.float64]:
    """(n, 2) blend of the straight start-target line and the trail between them (frame px)."""
    straight = np.linspace(start, target, n)
    if trail_xy is None or len(trail_xy) < 2 or preference <= 0:
        return straight
    seg = _segment_between(trail_xy, start, target)
    if len(seg) < 2:
        return straight
    along = resample_polyline(np.vstack([start, seg, target]), n)
    return (1.0 - preference) * straight + preference * along


def _runs(flags: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(first, last) index pairs of the runs of True in ``flags``."""
    out, i = [], 0
    while i < len(flags):
        if flags[i]:
            j = i
            while j + 1 < len(flags) and flags[j + 1]:
                j += 1
            out.append((i, j))
            i = j + 1
        else:
            i += 1
    return out


def around_obstacles(route: NDArray[np.float64], mask: NDArray[np.uint8], clearance_px: float,
                     other_side_prob: float, rng: np.random.Generator, iters: int = 60
                     ) -> NDArray[np.float64]:
    """Take the parts of ``route`` that come within ``clearance_px`` of an obstacle round it.

    Per conflicting run of points the obstacle is the connected component of the mask
    nearest to the run; the run is displaced sideways (tapered over the run and as much
    again on each side) until it clears the obstacle's extent by ``clearance_px``, on the
    side the route already leans to -- or, with probability ``other_side_prob``, the other
    side. Residual conflicts are pushed along the distance field's gradient. The first and
    last points stay where they are.
    """
    h, w = mask.shape
    obstacle = (mask != 0).astype(np.uint8)
    if not obstacle.any():
        return route.copy()
    n_comp, comp = cv2.connectedComponents(obstacle, connectivity=8)
    free = (1 - obstacle).astype(np.uint8)
    dist, nearest = cv2.distanceTransformWithLabels(free, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # nearest obstacle pixel of every pixel -> its component
    ys, xs = np.nonzero(obstacle == 1)
    label_to_comp = np.zeros(int(nearest.max()) + 1, dtype=np.int32)
    label_to_comp[nearest[ys, xs]] = comp[ys, xs]
    pts = route.copy()
    n = len(pts)
    near = sample_field(dist, pts) < clearance_px
    near[0] = near[-1] = False
    for a, b in _runs(near):
        mid = pts[(a + b) // 2]
        r, c = int(np.clip(round(mid[1]), 0, h - 1)), int(np.clip(round(mid[0]), 0, w - 1))
        k = int(label_to_comp[nearest[r, c]])
        cy, cx = np.nonzero(comp == k)
        if not len(cx):
            continue
        centroid = np.array([cx.mean(), cy.mean()])
        d = pts[min(b + 1, n - 1)] - pts[max(a - 1, 0)]
        d = d / (np.linalg.norm(d) + 1e-9)
        normal = np.array([-d[1], d[0]])
        lean = float((mid - centroid) @ normal)
        side = 1.0 if lean > 0 or (lean == 0 and rng.random() < 0.5) else -1.0
        if rng.random() < other_side_prob:
            side = -side
        extent = float(((np.column_stack([cx, cy]) - centroid) @ (normal * side)).max())
        shift = extent + 1.2 * clearance_px - float((mid - centroid) @ (normal * side))
        if shift <= 0:
            continue
        pad = b - a + 2
        lo, hi = max(a - pad, 1), min(b + pad, n - 2)
        idx = np.arange(lo, hi + 1)
        taper = np.clip(np.minimum((idx - lo + 1) / (a - lo + 1), (hi - idx + 1) / (hi - b + 1)), 0.0, 1.0)
        pts[lo:hi + 1] += (np.sin(0.5 * np.pi * taper) ** 2)[:, None] * (normal * side * shift)
    smooth = cv2.GaussianBlur(dist, (0, 0), 2.0)
    gy, gx = np.gradient(smooth)
    for _ in range(iters):
        dd = sample_field(dist, pts)
        bad = dd < clearance_px
        bad[0] = bad[-1] = False
        if not bad.any():
            break
        grad = np.column_stack([sample_field(gx, pts), sample_field(gy, pts)])
        grad /= np.linalg.norm(grad, axis=1, keepdims=True) + 1e-6
        pts[bad] += (grad * np.clip(clearance_px * 1.2 - dd, 0.5, 3.0)[:, None])[bad]
        pts[1:-1] = 0.25 * pts[:-2] + 0.5 * pts[1:-1] + 0.25 * pts[2:]
    pts[:, 0] = np.clip(pts[:, 0], 0.0, w - 1.0)
    pts[:, 1] = np.clip(pts[:, 1], 0.0, h - 1.0)
    return pts


def draw_guide(mask: NDArray[np.uint8], start_xy: NDArray[np.float64], target_xy: NDArray[np.float64],
               style: AnnotatorStyle, rng: np.random.Generator, *, px_per_m: float,
               trail_xy: NDArray[np.float64] | None = None, clearance_px: float = 0.0,
               route: NDArray[np.float64] | None = None, n_out: int = 16) -> NDArray[np.float64]:
    """A PathGuide drawn by ``style`` on one frame: (n_out, 2) frame px (module docstring).

    Args:
        mask: (H, W) the frame's class ids (0 = traversable background), what the person sees.
        start_xy, target_xy: (2,) where the person means to start (the UGV) and end.
        trail_xy: (K, 2) the trail's centreline in this frame, or None.
        clearance_px: how far the person keeps the route from obstacles.
        route: (K, 2) a route already chosen (an alternative PathGuide's sketch, from the UGV
            to its target): the person only clicks along it (steps 4-5); its ends stay.
    """
    h, w = mask.shape

    room = free_distance(mask) if clearance_px > 0 else None

    def slop(p: NDArray[np.float64], scale: float) -> NDArray[np.float64]:
        for _ in range(8):  # a click that lands on (or against) an obstacle is clicked again
            q = p + rng.normal(0.0, scale * style.endpoint_slop_m * px_per_m, 2)
            q = np.array([np.clip(q[0], 0.0, w - 1.0), np.clip(q[1], 0.0, h - 1.0)])
            if mask[int(round(q[1])), int(round(q[0]))] == 0 and (
                    room is None or sample_field(room, q[None])[0] >= min(clearance_px, sample_field(room, p[None])[0])):
                return q
        return np.asarray(p, dtype=np.float64)

    if route is None:
        # the UGV is in plain view and clicked on; the target is a spot on the ground
        start = slop(np.asarray(start_xy, float), START_SLOP)
        target = slop(np.asarray(target_xy, float), 1.0)
        route = intended_route(start, target, trail_xy, style.trail_preference)
        if clearance_px > 0:
            route = around_obstacles(route, mask, clearance_px, style.other_side_prob, rng)
    else:  # the sketch's ends are the task (the UGV, the chosen target): clicked exactly
        route = np.asarray(route, dtype=np.float64)
    length = float(np.hypot(*np.diff(route, axis=0).T).sum())
    n_clicks = int(np.clip(round(length / (style.click_spacing_m * px_per_m)) + 1, 2, 40))
    clicks = resample_polyline(route, n_clicks)
    if n_clicks > 2:
        clicks[1:-1] += rng.normal(0.0, style.tremor_m * px_per_m, clicks[1:-1].shape)
        chord = 0.5 * (clicks[:-2] + clicks[2:])
        clicks[1:-1] += style.corner_cut * (chord - clicks[1:-1])
    out = resample_polyline(spline_through(clicks, 8 * n_out), n_out)
    out[0], out[-1] = clicks[0], clicks[-1]
    out[:, 0] = np.clip(out[:, 0], 0.0, w - 1.0)
    out[:, 1] = np.clip(out[:, 1], 0.0, h - 1.0)
    return out


def on_background(path: NDArray[np.float64], mask: NDArray[np.uint8], skip_px: float = 3.0,
                  clearance_px: float = 0.0) -> bool:
    """Beyond its first ``skip_px`` the polyline (sampled every ~0.5 px) runs over traversable
    background (class 0), at least ``clearance_px`` from any obstacle."""
    dense = resample_polyline(np.asarray(path, dtype=np.float64),
                              max(2, int(2 * np.hypot(*np.diff(path, axis=0).T).sum()) + 2))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    pts = dense[s > skip_px]
    h, w = mask.shape
    rc = np.clip(np.rint(pts[:, ::-1]).astype(int), 0, [h - 1, w - 1])
    if not np.all(mask[rc[:, 0], rc[:, 1]] == 0):
        return False
    if clearance_px > 0:
        return bool(sample_field(free_distance(mask), pts).min() >= clearance_px) if len(pts) else True
    return True


def draw_clear_guide(mask: NDArray[np.uint8], start_xy: NDArray[np.float64], target_xy: NDArray[np.float64],
                     style: AnnotatorStyle, rng: np.random.Generator, *, tries: int = 4,
                     clearance_px: float = 0.0, **kwargs: object) -> NDArray[np.float64]:
    """:func:`draw_guide`, redrawn (up to ``tries`` times) while the drawing crosses an obstacle
    of the frame or comes closer to one than 0.9 ``clearance_px`` (past the UGV itself) -- a
    person sees the stroke over the rock and draws it again; after that they click the route
    slowly (every 0.5 m, no tremor, no corner cutting)."""
    skip = 3.0 + clearance_px  # the UGV may stand close to a rock it is passing
    for _ in range(tries):
        guide = draw_guide(mask, start_xy, target_xy, style, rng, clearance_px=clearance_px,
                           **kwargs)  # type: ignore[arg-type]
        if on_background(guide, mask, skip, 0.9 * clearance_px):
            return guide
    slow = AnnotatorStyle(style.name, style.weight, min(style.click_spacing_m, 0.5), 0.0, 0.0,
                          style.trail_preference, style.endpoint_slop_m, style.other_side_prob,
                          style.distance_guess_sd)
    return draw_guide(mask, start_xy, target_xy, slow, rng, clearance_px=clearance_px,
                      **kwargs)  # type: ignore[arg-type]
