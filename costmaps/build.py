"""Class masks, class probabilities or polygons -> float32 cost grids with clearance.

Every grid is (H, W) float32 in the frame's pixel grid (row = y, col = x), a finite
value >= 0 the traversal cost of a cell, ``np.inf`` lethal (never entered). The A*
move cost built on top of it is in :mod:`baselines.astar`.

Clearance follows nav2's inflation layer: with d the Euclidean distance (pixels,
cell centre to cell centre) from a cell to the nearest lethal cell, cells with
``d <= inscribed`` become lethal and cells with ``inscribed < d <= inflation`` get
``inflation_cost * exp(-k (d - inscribed))`` added to their class cost. The added cost
is a non-increasing function of d for every radius (:func:`clearance_profile`), so
no cell closer to an obstacle is cheaper than a farther one of the same class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from costmaps.config import CostConfig
from scenes.errors import DataFormatError


@dataclass(frozen=True, eq=False)
class CostMap:
    """A cost grid with its provenance.

    Attributes:
        cost: (H, W) float32 read-only, per-cell traversal cost, ``np.inf`` lethal.
        gsd_m: metres per pixel when known.
        class_table_hash: :meth:`CostConfig.table_hash` of the table that produced it.
        frame_id: the frame whose pixel grid this is ("" when not tied to a frame).
        transform: GDAL-order affine ``(a, b, c, d, e, f)`` pixel-corner -> map coordinates
            (x_map = a*col + b*row + c, y_map = d*col + e*row + f), or None.
        crs: coordinate reference system (WKT / "EPSG:n") when georeferenced, or None.
        meta: free-form provenance (source file, mode...).
    """

    cost: NDArray[np.float32]
    gsd_m: float | None = None
    class_table_hash: str = ""
    frame_id: str = ""
    transform: tuple[float, float, float, float, float, float] | None = None
    crs: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        arr = np.array(self.cost, dtype=np.float32)
        if arr.ndim != 2:
            raise DataFormatError(f"cost map must be (H, W), got shape {arr.shape}.")
        if np.isnan(arr).any() or (arr < 0).any():
            raise DataFormatError("cost map values must be >= 0 or +inf (no NaN, no negatives).")
        arr.setflags(write=False)
        object.__setattr__(self, "cost", arr)
        if self.transform is not None:
            object.__setattr__(self, "transform", tuple(float(v) for v in self.transform))

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.cost.shape[0]), int(self.cost.shape[1]))

    @property
    def lethal(self) -> NDArray[np.bool_]:
        """(H, W) bool, True where the cost is infinite."""
        return ~np.isfinite(self.cost)

    @property
    def georeferenced(self) -> bool:
        return self.transform is not None


def distance_to_lethal(lethal_mask: ArrayLike) -> NDArray[np.float32]:
    """(H, W) float32 Euclidean distance in pixels from each cell centre to the nearest lethal
    cell centre (0 on lethal cells; ``inf`` everywhere when no cell is lethal).

    Uses :func:`scipy.ndimage.distance_transform_edt` (exact EDT).
    """
    lethal = np.asarray(lethal_mask, dtype=bool)
    if lethal.ndim != 2:
        raise DataFormatError(f"lethal mask must be (H, W), got shape {lethal.shape}.")
    if not lethal.any():
        return np.full(lethal.shape, np.inf, dtype=np.float32)
    return ndimage.distance_transform_edt(~lethal).astype(np.float32)


def clearance_profile(d_px: ArrayLike, inscribed_px: float, inflation_px: float,
                      scaling_per_px: float, inflation_cost: float) -> NDArray[np.float64]:
    """Added cost as a function of the distance to the nearest lethal cell (nav2 semantics).

    Returns float64 of ``d_px``'s shape: inf for ``d <= inscribed_px`` (and d = 0),
    ``inflation_cost * exp(-scaling_per_px * (d - inscribed_px))`` for
    ``inscribed_px < d <= inflation_px``, 0 beyond. Non-increasing in d for all radii.
    """
    d = np.asarray(d_px, dtype=np.float64)
    out = np.zeros(d.shape, dtype=np.float64)
    band = (d > inscribed_px) & (d <= inflation_px)
    out[band] = inflation_cost * np.exp(-scaling_per_px * (d[band] - inscribed_px))
    out[(d <= inscribed_px) | (d <= 0)] = np.inf
    return out


def apply_clearance(base: ArrayLike, config: CostConfig, *, gsd_m: float | None = None,
                    lethal_mask: ArrayLike | None = None) -> NDArray[np.float32]:
    """Inflate a base cost grid around its lethal cells (``lethal_mask`` or ``~isfinite(base)``).

    Args:
        base: (H, W) float costs, inf lethal.
        config: ``config.clearance`` gives the radii (px, or m via ``gsd_m``).
        gsd_m: metres per pixel, needed when the radii are in metres.
        lethal_mask: (H, W) bool cells the distances are measured from (default: inf cells).
    Returns:
        (H, W) float32.
    """
    cost = np.array(base, dtype=np.float64)
    clr = config.clearance
    if not clr.enabled:
        return cost.astype(np.float32)
    ins, infl, k = clr.in_pixels(gsd_m)
    lethal = ~np.isfinite(cost) if lethal_mask is None else np.asarray(lethal_mask, dtype=bool)
    d = distance_to_lethal(lethal)
    cost = cost + clearance_profile(d, ins, infl, k, clr.inflation_cost)
    return cost.astype(np.float32)


def _lut(config: CostConfig) -> NDArray[np.float64]:
    lut = np.full(256, config.ignore_value, dtype=np.float64)
    lut[: len(config.classes)] = config.class_costs()
    return lut


def base_cost_from_mask(mask: ArrayLike, config: CostConfig) -> NDArray[np.float32]:
    """(H, W) integer class ids -> (H, W) float32 class costs (no clearance).

    Ids outside ``config.classes`` (e.g. the ignore index 255) cost ``config.ignore_cost``.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise DataFormatError(f"class mask must be (H, W), got shape {m.shape}.")
    if not np.issubdtype(m.dtype, np.integer):
        if np.issubdtype(m.dtype, np.floating) and np.all(m == np.round(m)):
            m = m.astype(np.int64)
        else:
            raise DataFormatError(f"class mask must hold integer class ids, got dtype {m.dtype}.")
    if m.size and (m.min() < 0 or m.max() > 255):
        raise DataFormatError(f"class ids must be in 0..255, got {m.min()}..{m.max()}.")
    return _lut(config)[m.astype(np.int64)].astype(np.float32)


def cost_from_mask(mask: ArrayLike, config: CostConfig | None = None, *,
                   gsd_m: float | None = None, frame_id: str = "",
                   meta: dict[str, Any] | None = None) -> CostMap:
    """Class mask -> :class:`CostMap` (class costs + clearance)."""
    config = config or CostConfig()
    base = base_cost_from_mask(mask, config)
    cost = apply_clearance(base, config, gsd_m=gsd_m)
    return CostMap(cost, gsd_m, config.table_hash(), frame_id,
                   meta={"source": "mask", **(meta or {})})


#: Per-pixel probability sums may be off by this much (uint8-quantised softmax: up to C/510)
#: and are renormalised; larger deviations are an error.
PROB_SUM_TOL = 0.05


def _check_probs(probs: ArrayLike, n_classes: int) -> NDArray[np.float64]:
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 3 or p.shape[0] != n_classes:
        raise DataFormatError(f"class probabilities must be (C={n_classes}, H, W), got shape "
                              f"{p.shape}.", fix="pass one channel per configured class, in order")
    if not np.all(np.isfinite(p)) or p.min() < -1e-6 or p.max() > 1 + 1e-6:
        raise DataFormatError("class probabilities must be finite and in [0, 1].")
    s = p.sum(axis=0)
    worst = float(np.abs(s - 1).max()) if s.size else 0.0
    if worst > PROB_SUM_TOL:
        raise DataFormatError(f"class probabilities must sum to 1 per pixel (worst sum off by "
                              f"{worst:.3g}).", fix="apply a softmax over the class axis")
    return np.clip(p, 0.0, 1.0) / np.maximum(s, 1e-12)


def lethal_probability(probs: ArrayLike, config: CostConfig) -> NDArray[np.float64]:
    """(H, W) float64 probability mass of the lethal classes."""
    p = _check_probs(probs, len(config.classes))
    lethal = np.array([math.isinf(v) for v in config.class_costs()])
    return p[lethal].sum(axis=0) if lethal.any() else np.zeros(p.shape[1:])


def expected_cost(probs: ArrayLike, config: CostConfig) -> NDArray[np.float32]:
    """Soft cost from (C, H, W) class probabilities (no clearance).

    A cell is lethal when the lethal classes' probability mass reaches
    ``config.soft_lethal_threshold``; otherwise it costs ``sum_c p_c * cost_c`` with lethal
    classes priced at ``config.soft_lethal_cost`` (a finite risk price).
    """
    p = _check_probs(probs, len(config.classes))
    costs = np.array(config.class_costs(), dtype=np.float64)
    lethal = np.isinf(costs)
    priced = np.where(lethal, config.soft_lethal_cost, costs)
    exp = np.tensordot(priced, p, axes=(0, 0))
    p_lethal = p[lethal].sum(axis=0) if lethal.any() else np.zeros(p.shape[1:])
    exp[p_lethal >= config.soft_lethal_threshold] = np.inf
    return exp.astype(np.float32)


def cost_from_probs(probs: ArrayLike, config: CostConfig | None = None, *, soft: bool = True,
                    gsd_m: float | None = None, frame_id: str = "",
                    meta: dict[str, Any] | None = None) -> CostMap:
    """(C, H, W) class probabilities -> :class:`CostMap`.

    ``soft=True``: the expected cost (:func:`expected_cost`); ``soft=False``: the argmax
    class mask through the hard table. Clearance is measured from the lethal cells.
    """
    config = config or CostConfig()
    if soft:
        base = expected_cost(probs, config)
    else:
        p = _check_probs(probs, len(config.classes))
        base = base_cost_from_mask(p.argmax(axis=0), config)
    cost = apply_clearance(base, config, gsd_m=gsd_m)
    return CostMap(cost, gsd_m, config.table_hash(), frame_id,
                   meta={"source": "probs", "soft": soft, **(meta or {})})


def _unknown_label_error(index: int, label: str, mapped: str, config: CostConfig, *,
                         path: str | Path | None = None) -> DataFormatError:
    """Shape ``index`` has a label (``label``, after ``costs.label_mapping``: ``mapped``) that
    is no class of ``config``: the error names the config keys a user sets, not Python
    arguments."""
    renamed = f" (mapped from {label!r} by costs.label_mapping)" if mapped != label else ""
    return DataFormatError(
        f"shape {index}: label {mapped!r}{renamed} is not a class; expected one of "
        f"{', '.join(config.classes)}.", path=path,
        fix=f"map it in the cost config, e.g. costs.label_mapping: {{{mapped}: <class>}} "
            f"(or {{{mapped}: null}} to drop it), or set costs.unknown_labels: ignore; in a "
            "`udav costmap --config` file these keys are top-level (label_mapping, "
            "unknown_labels)")


def mask_from_polygons(shapes: list[tuple[str, Any]], height: int, width: int,
                       config: CostConfig | None = None) -> NDArray[np.uint8]:
    """Rasterise (class name, shapely geometry) pairs in pixel coordinates to a class mask.

    Uses :func:`rasterio.features.rasterize` with the pixel-centre convention of
    :mod:`scenes.coords` (a pixel is inside when its centre is); later shapes paint over
    earlier ones, uncovered pixels are class 0 (background). Names go through
    ``config.label_mapping`` first (a null value drops the shape); a name that is then no
    class raises :class:`DataFormatError` unless ``config.unknown_labels`` is "ignore".
    Returns (H, W) uint8.
    """
    from rasterio.features import rasterize as rio_rasterize
    from rasterio.transform import Affine

    config = config or CostConfig()
    ids = {n: i for i, n in enumerate(config.classes)}
    pairs = []
    for i, (raw, geom) in enumerate(shapes):
        name = config.label_mapping.get(raw, raw)
        if name is None:  # dropped by costs.label_mapping
            continue
        if name not in ids:
            if config.unknown_labels == "ignore":
                continue
            raise _unknown_label_error(i, raw, name, config)
        if geom is None or geom.is_empty:
            continue
        pairs.append((geom, ids[name]))
    if not pairs:
        return np.zeros((height, width), dtype=np.uint8)
    # Pixel (col, row) has its centre at (x, y) = (col, row): corners sit at -0.5.
    transform = Affine(1.0, 0.0, -0.5, 0.0, 1.0, -0.5)
    return rio_rasterize(pairs, out_shape=(height, width), transform=transform, fill=0,
                         dtype="uint8")


def cost_from_polygons(shapes: list[tuple[str, Any]], height: int, width: int,
                       config: CostConfig | None = None, *, gsd_m: float | None = None,
                       frame_id: str = "") -> CostMap:
    """(class name, shapely geometry) pairs -> :class:`CostMap`."""
    config = config or CostConfig()
    mask = mask_from_polygons(shapes, height, width, config)
    return cost_from_mask(mask, config, gsd_m=gsd_m, frame_id=frame_id,
                          meta={"source": "polygons"})


def cost_from_labelme(json_path: str | Path, config: CostConfig | None = None, *,
                      gsd_m: float | None = None, frame_id: str = "") -> CostMap:
    """A LabelMe annotation -> :class:`CostMap` (rasterised by :func:`scenes.labelme.rasterize`,
    which repairs self-intersecting polygons with shapely), with ``config.label_mapping``."""
    from costmaps.rasterize import rasterize
    from scenes.labelme import read_labelme

    config = config or CostConfig()
    doc = read_labelme(json_path)
    mapping = dict(config.label_mapping)
    if config.unknown_labels == "error":  # checked here so the fix names the config keys
        for index, shape in enumerate(doc.shapes):
            mapped = mapping.get(shape.label, shape.label)
            if mapped is not None and mapped not in config.classes:
                raise _unknown_label_error(index, shape.label, mapped, config, path=doc.path)
    mask = rasterize(doc, config.classes, unknown=config.unknown_labels, mapping=mapping)
    return cost_from_mask(mask, config, gsd_m=gsd_m, frame_id=frame_id or Path(json_path).stem,
                          meta={"source": "labelme", "path": str(json_path)})
