"""Traversability and safety scores of planned paths, from a frame's class mask.

Geometric similarity to one annotation is not the only notion of quality (paper,
Conclusion): a path far from the PathGuide through open grass is fine, a close one
that clips a rock is not. Per path, on a class mask of its frame (LabelMe labels,
ground truth, or the segmentation baseline's prediction -- the ``mask_source``
column says which):

- ``collision_frac``: fraction of the path's arc length over lethal pixels
  (classes whose cost in the :class:`costmaps.config.CostConfig` table is lethal).
- ``first_collision_px``: arc length from the start to the first lethal sample
  (NaN when the path never collides).
- ``min_clearance_px`` / ``mean_clearance_px`` (and ``_m`` with a GSD): Euclidean
  distance to the nearest lethal pixel centre (:func:`costmaps.distance_to_lethal`,
  bilinear along the path; length-weighted mean; inf when the frame has no lethal pixel).
- ``traversal_cost``: line integral of the class cost table over the non-lethal
  part of the path (cost x px; the lethal part is ``collision_frac``).
- ``sharpest_turn_deg``: largest heading change at a vertex of the path resampled to
  ``turn_m`` points; ``mean_curvature_deg_per_px``: total absolute turning / length.
- ``straight_ratio``: arc length / start-target distance.
- ``inside_frac``: fraction of the length inside the frame.
- ``feasible``: 1.0 when collision-free, fully inside the frame and
  ``min_clearance_px > robot radius`` (inscribed), else 0.0 (NaN without a mask).

The distance field is computed once per frame (:class:`FrameField`) and reused for
every path on that frame; all paths of a frame are densified and sampled at once.
Route-set similarity (:func:`route_set_scores`) scores a path against every
acceptable route of its query (PathGuides of the frame to the same target, plus any
extra feasible routes) and keeps the nearest.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import map_coordinates

from costmaps import distance_to_lethal
from costmaps.build import base_cost_from_mask
from costmaps.config import CostConfig
from eval.metrics import DEFAULT_M, densify_batch, resample_batch, score_batch
from eval.scoring import ScoredRun
from scenes.coords import inside_image, xy_to_rc
from scenes.errors import ConfigError, DataFormatError, MissingFileError
from scenes.images import imread_unchanged

TRAV_COLUMNS: tuple[str, ...] = (
    "collision_frac", "first_collision_px", "min_clearance_px", "mean_clearance_px", "min_clearance_m",
    "mean_clearance_m", "traversal_cost", "sharpest_turn_deg", "mean_curvature_deg_per_px",
    "straight_ratio", "inside_frac", "feasible", "mask_source",
)
"""Columns added to ``per_query.csv`` when masks are supplied."""

ROUTESET_COLUMNS: tuple[str, ...] = ("ade_routeset", "chamfer_routeset", "hausdorff_routeset",
                                     "n_routes", "nearest_route")

EXTRA_COLUMN_SPECS: dict[str, tuple[str, str, str | None]] = {
    "feasible": ("Feasible", "{:.1f}%", "max"),
    "collision_frac": ("Collision", "{:.1f}%", "min"),
    "min_clearance_px": ("Min clearance (px)", "{:.1f}", "max"),
    "mean_clearance_px": ("Mean clearance (px)", "{:.1f}", "max"),
    "min_clearance_m": ("Min clearance (m)", "{:.2f}", "max"),
    "traversal_cost": ("Cost", "{:.1f}", "min"),
    "sharpest_turn_deg": ("Sharpest turn (deg)", "{:.0f}", "min"),
    "straight_ratio": ("Length / straight", "{:.2f}", None),
    "ade_routeset": ("ADE route set (px)", "{:.1f}", "min"),
}
"""Traversability columns the paper-style tables can add (header, format, best); off by default."""

PERCENT_COLUMNS = ("feasible", "collision_frac")


@dataclass(frozen=True)
class TraversabilityConfig:
    """Settings of the traversability scores.

    Attributes:
        robot_radius_px: the robot's inscribed radius; feasible needs min clearance above it.
        robot_radius_m: the same in metres (needs the frame's GSD; overrides px when set).
        step_px: arc-length spacing of the samples along each path.
        start_exempt_px: arc length at the start ignored for collision and clearance (the
            start sits on the robot itself, which a mask may label).
        turn_m: resampling points for the turn/curvature scores.
    """

    robot_radius_px: float = 0.0
    robot_radius_m: float | None = None
    step_px: float = 1.0
    start_exempt_px: float = 0.0
    turn_m: int = DEFAULT_M

    def __post_init__(self) -> None:
        for key in ("robot_radius_px", "step_px", "start_exempt_px"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0) or (key == "step_px" and v == 0):
                raise ConfigError(f"{v!r} must be a finite number {'> 0' if key == 'step_px' else '>= 0'}.",
                                  key=key)
        if self.robot_radius_m is not None and not (math.isfinite(self.robot_radius_m)
                                                    and self.robot_radius_m >= 0):
            raise ConfigError(f"{self.robot_radius_m!r} must be >= 0.", key="robot_radius_m")
        if self.turn_m < 3:
            raise ConfigError(f"turn_m {self.turn_m} must be >= 3.", key="turn_m")

    def radius_px(self, gsd_m: float | None) -> float:
        if self.robot_radius_m is None:
            return self.robot_radius_px
        if gsd_m is None or not gsd_m > 0:
            raise ConfigError("robot_radius_m needs the frame's ground sample distance.",
                              key="robot_radius_m", fix="set gsd_m in flight.json or give the radius in px")
        return self.robot_radius_m / gsd_m


@dataclass(frozen=True)
class FrameField:
    """One frame's lethal mask, clearance field and cost grid (computed once, reused).

    Attributes:
        lethal: (H, W) bool lethal pixels.
        clearance_px: (H, W) float32 distance to the nearest lethal pixel centre (px).
        cost: (H, W) float32 class cost per pixel (inf lethal).
        gsd_m: metres per pixel, or None.
        source: where the mask came from ("labels", "truth", "segmentation", ...).
        cost_table_hash: :meth:`costmaps.config.CostConfig.table_hash` of the cost table.
    """

    lethal: NDArray[np.bool_]
    clearance_px: NDArray[np.float32]
    cost: NDArray[np.float32]
    gsd_m: float | None = None
    source: str = "labels"
    frame_id: str = ""
    cost_table_hash: str = field(default="", compare=False)

    @classmethod
    def from_mask(cls, mask: ArrayLike, cost_config: CostConfig | None = None, *,
                  gsd_m: float | None = None, source: str = "labels", frame_id: str = "") -> FrameField:
        """From an (H, W) integer class-id mask (ids of ``cost_config.classes``)."""
        cfg = cost_config or CostConfig()
        cost = base_cost_from_mask(mask, cfg)
        lethal = ~np.isfinite(cost)
        return cls(lethal, distance_to_lethal(lethal), cost, gsd_m, source, frame_id, cfg.table_hash())

    @property
    def shape(self) -> tuple[int, int]:
        return self.lethal.shape  # type: ignore[return-value]


def _turns(paths: Sequence[ArrayLike], m: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(sharpest turn deg, total absolute turning deg) per path, on the m-point resampling."""
    xy, _ = resample_batch(paths, m)
    d = np.diff(xy, axis=1)                                   # (Q, m-1, 2)
    heading = np.arctan2(d[..., 1], d[..., 0])
    valid = np.hypot(d[..., 0], d[..., 1]) > 1e-9
    turn = np.abs((np.diff(heading, axis=1) + np.pi) % (2 * np.pi) - np.pi)
    turn = np.where(valid[:, 1:] & valid[:, :-1], turn, 0.0)
    return np.degrees(turn.max(axis=1)), np.degrees(turn.sum(axis=1))


def score_on_field(paths: Sequence[ArrayLike], frame: FrameField,
                   config: TraversabilityConfig = TraversabilityConfig()) -> pd.DataFrame:
    """Traversability scores of Q paths on one frame (vectorised over paths and samples).

    Args:
        paths: Q (N_q, 2) paths in this frame's Image 1 pixels.
    Returns:
        DataFrame with Q rows and :data:`TRAV_COLUMNS`.
    """
    q_count = len(paths)
    if q_count == 0:
        return pd.DataFrame(columns=list(TRAV_COLUMNS))
    h, w = frame.shape
    xy, owner, s, length = densify_batch(paths, config.step_px)
    counts = np.bincount(owner, minlength=q_count)
    spacing = np.where(counts > 1, length / np.maximum(counts - 1, 1), 0.0)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    is_end = np.zeros(len(owner), dtype=bool)
    is_end[first] = True
    is_end[first + counts - 1] = True
    weight = np.where(is_end, 0.5, 1.0) * spacing[owner]     # trapezoid arc-length weights
    zero_len = length <= 0
    weight = np.where(zero_len[owner], 1.0 / counts[owner], weight)
    norm = np.where(zero_len, 1.0, length)

    rc = xy_to_rc(xy)
    inside = inside_image(xy, w, h)
    r = np.clip(rc[:, 0], 0, h - 1)
    c = np.clip(rc[:, 1], 0, w - 1)
    lethal = frame.lethal[r, c] & inside
    cost = frame.cost[r, c].astype(np.float64)
    if np.isfinite(frame.clearance_px).all():
        clear = map_coordinates(frame.clearance_px, [np.clip(xy[:, 1], 0, h - 1), np.clip(xy[:, 0], 0, w - 1)],
                                order=1, mode="nearest").astype(np.float64)
    else:  # no lethal pixel in the frame (costmaps gives inf everywhere); bilinear of inf is NaN
        clear = np.full(len(xy), np.inf)
    clear = np.where(lethal, 0.0, clear)
    active = s >= config.start_exempt_px
    wa = np.where(active, weight, 0.0)
    active_len = np.bincount(owner, wa, minlength=q_count)
    active_norm = np.where(active_len > 0, active_len, 1.0)

    collision = np.bincount(owner, wa * lethal, minlength=q_count) / active_norm
    first_hit = np.full(q_count, np.inf)
    np.minimum.at(first_hit, owner[lethal & active], s[lethal & active])
    first_hit[~np.isfinite(first_hit)] = np.nan
    min_clear = np.full(q_count, np.inf)
    np.minimum.at(min_clear, owner[active], clear[active])
    finite_clear = np.isfinite(clear)
    mean_clear = np.where(
        np.bincount(owner, wa * ~finite_clear, minlength=q_count) > 0, np.inf,
        np.bincount(owner, np.where(finite_clear, wa * clear, 0.0), minlength=q_count) / active_norm)
    trav = np.bincount(owner, np.where(np.isfinite(cost), weight * cost, 0.0), minlength=q_count)
    inside_frac = np.bincount(owner, weight * inside, minlength=q_count) / norm
    sharpest, total_turn = _turns(paths, config.turn_m)
    ends = np.array([[np.asarray(p, float)[0], np.asarray(p, float)[-1]] for p in paths])
    chord = np.hypot(*(ends[:, 1] - ends[:, 0]).T)
    radius = config.radius_px(frame.gsd_m)
    feasible = (collision == 0) & (inside_frac >= 1.0 - 1e-9) & (min_clear > radius)
    gsd = frame.gsd_m if frame.gsd_m else np.nan
    with np.errstate(divide="ignore", invalid="ignore"):
        return pd.DataFrame({
            "collision_frac": collision, "first_collision_px": first_hit,
            "min_clearance_px": min_clear, "mean_clearance_px": mean_clear,
            "min_clearance_m": min_clear * gsd, "mean_clearance_m": mean_clear * gsd,
            "traversal_cost": trav, "sharpest_turn_deg": sharpest,
            "mean_curvature_deg_per_px": np.where(length > 0, total_turn / norm, 0.0),
            "straight_ratio": np.where(chord > 0, length / np.where(chord > 0, chord, 1.0), np.nan),
            "inside_frac": inside_frac, "feasible": feasible.astype(float), "mask_source": frame.source,
        })


FrameKey = tuple[str, str]
"""(flight, frame_id)."""


def score_rows(paths: Sequence[ArrayLike | None], keys: Sequence[FrameKey],
               fields: Mapping[FrameKey, FrameField],
               config: TraversabilityConfig = TraversabilityConfig()) -> pd.DataFrame:
    """Traversability of many paths on many frames: rows without a path or a field get NaN
    and ``mask_source`` "none". Paths are grouped by frame so each field is used once."""
    out = pd.DataFrame(np.nan, index=range(len(paths)), columns=list(TRAV_COLUMNS))
    out["mask_source"] = "none"
    groups: dict[FrameKey, list[int]] = {}
    for i, (p, k) in enumerate(zip(paths, keys, strict=True)):
        if p is not None and k in fields:
            groups.setdefault(k, []).append(i)
    for k, idx in groups.items():
        scores = score_on_field([paths[i] for i in idx], fields[k], config)  # type: ignore[misc]
        out.loc[idx, list(TRAV_COLUMNS)] = scores.to_numpy(dtype=object)
    for c in TRAV_COLUMNS:
        if c != "mask_source":
            out[c] = out[c].astype(float)
    return out


def route_set_scores(paths: Sequence[ArrayLike | None], route_sets: Sequence[Sequence[tuple[str, ArrayLike]]],
                     m: int = DEFAULT_M) -> pd.DataFrame:
    """Similarity to the nearest acceptable route (vectorised over all path x route pairs).

    Args:
        paths: Q paths (None: not scored).
        route_sets: per path, (route id, (L, 2) route) pairs: the acceptable routes.
    Returns:
        Q rows: ade_routeset, chamfer_routeset, hausdorff_routeset (each the minimum over
        the set, taken independently), n_routes, nearest_route (id of the ADE-nearest).
    """
    owner, preds, routes, ids = [], [], [], []
    for i, (p, rs) in enumerate(zip(paths, route_sets, strict=True)):
        if p is None:
            continue
        for rid, r in rs:
            owner.append(i)
            preds.append(np.asarray(p, float))
            routes.append(np.asarray(r, float))
            ids.append(rid)
    out = pd.DataFrame({"ade_routeset": np.nan, "chamfer_routeset": np.nan, "hausdorff_routeset": np.nan,
                        "n_routes": [len(rs) for rs in route_sets], "nearest_route": ""},
                       index=range(len(paths)))
    if not preds:
        return out
    sc = score_batch(preds, routes, m)
    pairs = pd.DataFrame({"owner": owner, "ade": sc.ade, "chamfer": sc.chamfer,
                          "hausdorff": sc.hausdorff, "rid": ids})
    best = pairs.groupby("owner").agg(ade=("ade", "min"), chamfer=("chamfer", "min"),
                                      hausdorff=("hausdorff", "min"))
    nearest = pairs.loc[pairs.groupby("owner")["ade"].idxmin()].set_index("owner")["rid"]
    out.loc[best.index, "ade_routeset"] = best["ade"].to_numpy()
    out.loc[best.index, "chamfer_routeset"] = best["chamfer"].to_numpy()
    out.loc[best.index, "hausdorff_routeset"] = best["hausdorff"].to_numpy()
    out.loc[nearest.index, "nearest_route"] = nearest.to_numpy()
    return out


def route_sets_from_references(refs: Sequence[object], *, target_tol_px: float,
                               extra: Mapping[str, Sequence[ArrayLike]] | None = None
                               ) -> dict[str, list[tuple[str, NDArray[np.float64]]]]:
    """Acceptable routes per query id: every reference of the same flight and frame whose
    end lies within ``target_tol_px`` of the query's target (itself included), plus
    ``extra[query_id]`` routes (ids ``<query_id>#extra<k>``)."""
    by_frame: dict[FrameKey, list[object]] = {}
    for r in refs:
        by_frame.setdefault((r.flight, r.frame_id), []).append(r)  # type: ignore[attr-defined]
    out: dict[str, list[tuple[str, NDArray[np.float64]]]] = {}
    for r in refs:
        tgt = r.waypoints[-1]  # type: ignore[attr-defined]
        same = [(o.query_id, o.waypoints) for o in by_frame[(r.flight, r.frame_id)]  # type: ignore[attr-defined]
                if np.hypot(*(o.waypoints[-1] - tgt)) <= target_tol_px]  # type: ignore[attr-defined]
        for k, e in enumerate((extra or {}).get(r.query_id, [])):  # type: ignore[attr-defined]
            same.append((f"{r.query_id}#extra{k}", np.asarray(e, float)))  # type: ignore[attr-defined]
        out[r.query_id] = same  # type: ignore[attr-defined]
    return out


# -- masks from disk -----------------------------------------------------------------

def read_mask(path: str | Path) -> NDArray[np.uint8]:
    """An (H, W) class-id mask from a single-channel PNG or an .npy file."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "class mask")
    if path.suffix == ".npy":
        arr = np.load(path, allow_pickle=False)
    else:
        arr = imread_unchanged(path)
        if arr is None:
            raise DataFormatError("not a readable image.", path=path)
    if arr.ndim != 2:
        raise DataFormatError(f"a class mask must be single-channel (H, W), got shape {arr.shape}.",
                              path=path, fix="write class ids as a grey PNG, not a colourised one")
    return arr.astype(np.uint8)


def _find_mask(masks_dir: Path, flight: str, frame_id: str) -> Path | None:
    for cand in (masks_dir / flight / f"{frame_id}.png", masks_dir / flight / f"{frame_id}.npy",
                 masks_dir / f"{frame_id}.png", masks_dir / f"{frame_id}.npy"):
        if cand.is_file():
            return cand
    return None


def build_fields(frames: Sequence[FrameKey], *, flights: Sequence[str | Path] = (),
                 masks_dir: str | Path | None = None, mask_source: str = "segmentation",
                 cost_config: CostConfig | None = None, gsd_m: float | None = None
                 ) -> dict[FrameKey, FrameField | None]:
    """The :class:`FrameField` of each frame (None: no mask): from its LabelMe labels in a
    flight folder when it has them, else from ``masks_dir`` (flagged ``mask_source``, e.g. the
    segmentation baseline's predictions). Frames are independent, so a run may build each
    flight's on its own worker and merge the dicts."""
    from costmaps.rasterize import rasterize
    from scenes.flight import read_flight

    cfg = cost_config or CostConfig()
    flight_data = {}
    for root in flights:
        data = read_flight(root)
        flight_data[data.name] = data
    fields: dict[FrameKey, FrameField | None] = {}
    for key in dict.fromkeys(frames):
        flight, frame_id = key
        fd = flight_data.get(flight)
        g = gsd_m if gsd_m is not None else (fd.gsd_m if fd is not None else None)
        label = fd.label_path(frame_id) if fd is not None else None
        if label is not None:
            mask = rasterize(label, cfg.classes, unknown=cfg.unknown_labels, mapping=cfg.label_mapping)
            fields[key] = FrameField.from_mask(mask, cfg, gsd_m=g, source="labels", frame_id=frame_id)
            continue
        path = _find_mask(Path(masks_dir), flight, frame_id) if masks_dir is not None else None
        fields[key] = None if path is None else FrameField.from_mask(
            read_mask(path), cfg, gsd_m=g, source=mask_source, frame_id=frame_id)
    return fields


def field_notes(fields: Mapping[FrameKey, FrameField | None], frames: Sequence[FrameKey],
                cost_config: CostConfig | None = None) -> list[str]:
    """The notes on where the masks of ``frames`` came from (every frame is a key of ``fields``)."""
    cfg = cost_config or CostConfig()
    counts: dict[str, int] = {}
    lacking = 0
    for key in dict.fromkeys(frames):
        f = fields[key]
        if f is None:
            lacking += 1
        else:
            counts[f.source] = counts.get(f.source, 0) + 1
    notes = ["Traversability masks: " + ", ".join(f"{n} frame(s) from {s}" for s, n in counts.items())
             + f"; cost table {cfg.table_hash()}; lethal classes {', '.join(cfg.lethal_classes())}."]
    if lacking:
        notes.append(f"{lacking} frame(s) have no mask; their traversability columns are empty "
                     "(mask_source none).")
    return notes


def load_fields(frames: Sequence[FrameKey], *, flights: Sequence[str | Path] = (),
                masks_dir: str | Path | None = None, mask_source: str = "segmentation",
                cost_config: CostConfig | None = None, gsd_m: float | None = None
                ) -> tuple[dict[FrameKey, FrameField], list[str]]:
    """:func:`build_fields` of ``frames`` (those with a mask) and :func:`field_notes`."""
    built = build_fields(frames, flights=flights, masks_dir=masks_dir, mask_source=mask_source,
                         cost_config=cost_config, gsd_m=gsd_m)
    return {k: v for k, v in built.items() if v is not None}, field_notes(built, frames, cost_config)


def add_traversability(run: ScoredRun, fields: Mapping[FrameKey, FrameField],
                       config: TraversabilityConfig = TraversabilityConfig(), *,
                       route_sets: Mapping[str, Sequence[tuple[str, ArrayLike]]] | None = None,
                       notes: Sequence[str] = ()) -> ScoredRun:
    """A copy of ``run`` with :data:`TRAV_COLUMNS` (and, with ``route_sets``,
    :data:`ROUTESET_COLUMNS`) appended to ``per_query``."""
    if len(run.paths) != len(run.per_query):
        raise DataFormatError("this scored run carries no paths; score it with eval.scoring first.")
    df = run.per_query.reset_index(drop=True)
    keys = list(zip(df["dataset"].astype(str), df["frame_id"].astype(str), strict=True))
    trav = score_rows(list(run.paths), keys, fields, config)
    df = pd.concat([df, trav], axis=1)
    more = list(notes)
    more.append(f"Feasible: collision-free, inside the frame and min clearance > robot radius "
                f"({config.robot_radius_m:g} m)" if config.robot_radius_m is not None else
                f"Feasible: collision-free, inside the frame and min clearance > robot radius "
                f"({config.robot_radius_px:g} px); start exempt {config.start_exempt_px:g} px.")
    if route_sets is not None:
        sets = [list(route_sets.get(q, [])) for q in df["query_id"]]
        rs = route_set_scores(list(run.paths), sets, run.config.m)
        df = pd.concat([df, rs], axis=1)
        more.append("Route set: nearest of the frame's references to the same target (and extra routes).")
    return ScoredRun(df, run.config, (*run.notes, *more), run.inputs, run.producers, run.paths)


def with_traversability(run: ScoredRun, *, flights: Sequence[str | Path] = (),
                        masks_dir: str | Path | None = None, mask_source: str = "segmentation",
                        cost_config: CostConfig | None = None, gsd_m: float | None = None,
                        config: TraversabilityConfig = TraversabilityConfig(),
                        route_refs: Sequence[object] | None = None,
                        route_tol_px: float | None = None,
                        built: Mapping[FrameKey, FrameField | None] | None = None) -> ScoredRun:
    """:func:`add_traversability` with the masks of the scored frames loaded by
    :func:`load_fields` (or taken from ``built``, :func:`build_fields` of at least those frames)
    and, when ``route_refs`` and ``route_tol_px`` are given, the route sets of
    :func:`route_sets_from_references` (used by `udav score` and `udav run`)."""
    df = run.per_query
    frames = list(zip(df["dataset"].astype(str), df["frame_id"].astype(str), strict=True))
    if built is None:
        fields, notes = load_fields(frames, flights=flights, masks_dir=masks_dir, mask_source=mask_source,
                                    cost_config=cost_config, gsd_m=gsd_m)
    else:
        fields = {k: f for k in dict.fromkeys(frames) if (f := built[k]) is not None}
        notes = field_notes(built, frames, cost_config)
    route_sets = None
    if route_refs is not None and route_tol_px is not None:
        route_sets = route_sets_from_references(route_refs, target_tol_px=route_tol_px)
    return add_traversability(run, fields, config, route_sets=route_sets, notes=notes)
