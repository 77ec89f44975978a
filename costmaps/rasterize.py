"""Rasterising LabelMe shapes into class-id masks (and one shape into a boolean mask).

Every mask the toolkit builds from annotations starts here: cost maps from labels
(:mod:`costmaps.build`), segmentation targets, the traversability masks of the evaluator and
registration's masks of moving objects. LabelMe's shapes are read by :mod:`scenes.labelme`;
line widths and point radii default to LabelMe's own.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray

from scenes.errors import DataFormatError
from scenes.labelme import (
    DEFAULT_LINE_WIDTH_PX,
    DEFAULT_POINT_RADIUS_PX,
    LabelMeDoc,
    Shape,
    read_labelme,
)

__all__ = ["rasterize", "shape_to_mask"]

_SHIFT = 8  # fillPoly fixed-point bits: vertices at 1/256 px




def rasterize(
    json_path: str | Path | LabelMeDoc,
    class_names: Sequence[str] | Any,
    *,
    unknown: Literal["error", "ignore"] = "error",
    mapping: Mapping[str, str | None] | None = None,
    root: str | Path | None = None,
    line_width_px: float = DEFAULT_LINE_WIDTH_PX,
    point_radius_px: float = DEFAULT_POINT_RADIUS_PX,
) -> NDArray[np.uint8]:
    """Rasterise a LabelMe file to a class-id mask.

    Args:
        json_path: the LabelMe file (or an already read :class:`LabelMeDoc`).
        class_names: class names in id order (``class_names[i]`` gets id ``i``; index 0 is
            the background), or a :class:`scenes.classes.ClassMap`.
        unknown: what a label not in ``class_names`` (after ``mapping``) does: "error"
            raises :class:`DataFormatError` naming the file, shape, label and class names;
            "ignore" skips the shape.
        mapping: label renames applied first, e.g. ``{"stone": "rock"}``; a value of None
            drops that label's shapes (e.g. ``{"ugv": None}`` for the UGV marker point).
        root: dataset root for the imagePath containment check (see :func:`read_labelme`).
        line_width_px: width of line/linestrip shapes (LabelMe's default 10).
        point_radius_px: radius of point/points discs (LabelMe's default 5).

    Returns:
        (imageHeight, imageWidth) uint8, shapes painted in file order (later over earlier),
        0 where no shape lies. Rules per shape type: see the module docstring.
    """
    names = _class_names(class_names)
    if unknown not in ("error", "ignore"):
        raise DataFormatError(f"unknown={unknown!r}; expected 'error' or 'ignore'.")
    if not (line_width_px > 0 and point_radius_px >= 0):
        raise DataFormatError(f"line_width_px must be > 0 and point_radius_px >= 0, got "
                              f"{line_width_px}, {point_radius_px}.")
    doc = json_path if isinstance(json_path, LabelMeDoc) else read_labelme(json_path, root)
    ids = {n: i for i, n in enumerate(names)}
    mapping = dict(mapping or {})
    out = np.zeros((doc.image_height, doc.image_width), dtype=np.uint8)
    for index, shape in enumerate(doc.shapes):
        label = mapping.get(shape.label, shape.label)
        if label is None:
            continue
        if label not in ids:
            if unknown == "ignore":
                continue
            renamed = f" (mapped from {shape.label!r})" if label != shape.label else ""
            raise DataFormatError(
                f"shape {index}: label {label!r}{renamed} is not a class; classes are "
                f"{', '.join(names)}.", path=doc.path,
                fix=f"map it in the config's label_mapping (costs.label_mapping for cost maps, "
                    f"segmentation.config.data.label_mapping for training), e.g. {{{label}: <class>}}, "
                    "or set unknown_labels: ignore there, or add the class to the classes file",
            )
        _paint(out, shape, ids[label], line_width_px, point_radius_px)
    return out


def shape_to_mask(shape: Shape, height: int, width: int, *,
                  line_width_px: float = DEFAULT_LINE_WIDTH_PX,
                  point_radius_px: float = DEFAULT_POINT_RADIUS_PX) -> NDArray[np.bool_]:
    """(height, width) bool: the pixels one shape marks (rules in the module docstring)."""
    canvas = np.zeros((height, width), dtype=np.uint8)
    _paint(canvas, shape, 1, line_width_px, point_radius_px)
    return canvas.astype(bool)


def _class_names(class_names: Any) -> tuple[str, ...]:
    names = tuple(getattr(class_names, "names", class_names))
    if not names or not all(isinstance(n, str) for n in names):
        raise DataFormatError(f"class_names must be a non-empty sequence of strings, got "
                              f"{class_names!r}.")
    if len(set(names)) != len(names):
        raise DataFormatError(f"class names repeat: {names}.")
    if len(names) > 255:
        raise DataFormatError(f"{len(names)} classes do not fit a uint8 mask (at most 255).")
    return names


def _paint(out: NDArray[np.uint8], shape: Shape, value: int, line_width_px: float,
           point_radius_px: float) -> None:
    """Paint ``value`` into ``out`` (H, W) where ``shape`` lies."""
    pts = shape.points
    st = shape.shape_type
    if st == "rectangle" and len(pts) == 2:
        (x0, y0), (x1, y1) = pts
        _fill_polygon(out, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), value)
    elif st in ("polygon", "rectangle", "oriented_rectangle"):
        _fill_polygon(out, pts, value)
    elif st == "circle":
        _paint_disc(out, pts[0], float(np.hypot(*(pts[1] - pts[0]))), value)
    elif st in ("point", "points"):
        for p in pts:
            _paint_disc(out, p, point_radius_px, value)
    elif st in ("line", "linestrip"):
        _paint_polyline(out, pts, line_width_px / 2.0, value)
    elif st == "mask":
        assert shape.mask is not None  # guaranteed by Shape validation
        _paint_patch(out, pts[0], shape.mask, value)
    else:  # unreachable: Shape validates shape_type
        raise DataFormatError(f"unknown shape_type {st!r}.")


def _fill_polygon(out: NDArray[np.uint8], xy: NDArray[np.float64], value: int) -> None:
    """Boundary-inclusive fill of a polygon, repaired with shapely when self-intersecting.

    Geometry reaching outside the image is clipped to the image area first: OpenCV
    clamps sub-pixel spans beyond the border onto the border column, which would mark
    pixels the polygon does not reach.
    """
    h, w = out.shape
    inside = bool(np.all((xy >= -0.5) & (xy <= np.array([w - 0.5, h - 0.5]))))
    poly = shapely.Polygon(xy)
    if inside and poly.is_valid and poly.area > 0:
        rings = [xy]
    else:
        geom = (poly if poly.is_valid else
                shapely.make_valid(poly, method="structure", keep_collapsed=False))
        if geom.is_empty or geom.area == 0:  # zero-area polygon: mark its outline, 1 px
            _paint_polyline(out, np.vstack([xy, xy[:1]]), 0.5, value)
            return
        if not inside:
            geom = shapely.clip_by_rect(geom, -0.5, -0.5, w - 0.5, h - 0.5)
        rings = []
        for part in getattr(geom, "geoms", [geom]):
            if isinstance(part, shapely.Polygon) and not part.is_empty and part.area > 0:
                rings.append(np.asarray(part.exterior.coords)[:-1])
                rings.extend(np.asarray(r.coords)[:-1] for r in part.interiors)
        if not rings:
            return
    fixed_rings = [np.rint(r * (1 << _SHIFT)).astype(np.int32) for r in rings]
    cv2.fillPoly(out, fixed_rings, int(value), cv2.LINE_8, _SHIFT)  # even-odd over all rings


def _window(out: NDArray[np.uint8], x0: float, y0: float, x1: float,
            y1: float) -> tuple[slice, slice] | None:
    """Row/col slices of pixels whose centres lie in [x0, x1] x [y0, y1], or None if none."""
    h, w = out.shape
    c0, c1 = max(math.ceil(x0), 0), min(math.floor(x1), w - 1)
    r0, r1 = max(math.ceil(y0), 0), min(math.floor(y1), h - 1)
    if c0 > c1 or r0 > r1:
        return None
    return slice(r0, r1 + 1), slice(c0, c1 + 1)


def _paint_disc(out: NDArray[np.uint8], c: NDArray[np.float64], radius: float,
                value: int) -> None:
    win = _window(out, c[0] - radius, c[1] - radius, c[0] + radius, c[1] + radius)
    if win is not None:
        ys, xs = np.ogrid[win[0], win[1]]
        inside = (xs - c[0]) ** 2 + (ys - c[1]) ** 2 <= radius * radius
        out[win][inside] = value
    col, row = int(np.rint(c[0])), int(np.rint(c[1]))
    if 0 <= row < out.shape[0] and 0 <= col < out.shape[1]:
        out[row, col] = value


def _paint_polyline(out: NDArray[np.uint8], xy: NDArray[np.float64], half_width: float,
                    value: int) -> None:
    """Pixels within ``half_width`` (at least 0.5 px) of any segment (round caps and joints)."""
    hw = max(half_width, 0.5)
    for a, b in zip(xy[:-1], xy[1:], strict=True):
        win = _window(out, min(a[0], b[0]) - hw, min(a[1], b[1]) - hw,
                      max(a[0], b[0]) + hw, max(a[1], b[1]) + hw)
        if win is None:
            continue
        ys, xs = np.ogrid[win[0], win[1]]
        d = b - a
        denom = float(d @ d)
        if denom == 0.0:
            t = np.zeros(np.broadcast_shapes(xs.shape, ys.shape))
        else:
            t = np.clip(((xs - a[0]) * d[0] + (ys - a[1]) * d[1]) / denom, 0.0, 1.0)
        dist2 = (xs - a[0] - t * d[0]) ** 2 + (ys - a[1] - t * d[1]) ** 2
        out[win][dist2 <= hw * hw] = value


def _paint_patch(out: NDArray[np.uint8], corner: NDArray[np.float64], patch: NDArray[np.bool_],
                 value: int) -> None:
    h, w = out.shape
    x1, y1 = (int(v) for v in np.rint(corner))
    ph, pw = patch.shape
    r0, r1 = max(y1, 0), min(y1 + ph, h)
    c0, c1 = max(x1, 0), min(x1 + pw, w)
    if r0 < r1 and c0 < c1:
        sub = patch[r0 - y1:r1 - y1, c0 - x1:c1 - x1]
        out[r0:r1, c0:c1][sub] = value
