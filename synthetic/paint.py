"""Anti-aliased polygon painting into a float RGB canvas and a class mask.

OpenCV fills polygons (``fillPoly`` with sub-pixel ``shift`` and ``LINE_AA``) but
has no notion of a shader or of a class mask kept in step with the colours; this
thin layer adds both. All polygons are (K, 2) float64 world pixels (x right, y
down); ``origin_xy`` is the world position of the canvas's pixel (0, 0).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

#: shade(region (h, w, 3) float32 current colours, xx (h, w) world x, yy (h, w) world y) -> (h, w, 3)
Shader = Callable[[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]], NDArray[np.float32]]

_SHIFT = 4


def polygon_alpha(poly_xy: NDArray[np.float64], origin_xy: tuple[float, float],
                  shape: tuple[int, int]) -> tuple[tuple[int, int, int, int], NDArray[np.float32]] | None:
    """Coverage of a polygon over a canvas: ((x0, y0, x1, y1) bbox in canvas px, (h, w) alpha in [0, 1])."""
    pts = np.asarray(poly_xy, dtype=np.float64) - np.asarray(origin_xy, dtype=np.float64)
    h_img, w_img = shape
    x0 = max(int(np.floor(pts[:, 0].min())) - 1, 0)
    y0 = max(int(np.floor(pts[:, 1].min())) - 1, 0)
    x1 = min(int(np.ceil(pts[:, 0].max())) + 2, w_img)
    y1 = min(int(np.ceil(pts[:, 1].max())) + 2, h_img)
    if x1 <= x0 or y1 <= y0:
        return None
    a = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    fixed = np.round((pts - [x0, y0]) * (1 << _SHIFT)).astype(np.int32)
    cv2.fillPoly(a, [fixed], 255, lineType=cv2.LINE_AA, shift=_SHIFT)
    return (x0, y0, x1, y1), a.astype(np.float32) / 255.0


def paint(canvas: NDArray[np.float32], mask: NDArray[np.uint8] | None,
          origin_xy: tuple[float, float], poly_xy: NDArray[np.float64],
          shade: Shader | tuple[float, float, float], *, class_id: int | None = None,
          opacity: float = 1.0) -> None:
    """Blend ``shade`` inside the polygon into ``canvas`` (H, W, 3) float32 in place.

    Where coverage >= 0.5 the mask (H, W) uint8 gets ``class_id`` (if both given), so
    colours and labels agree pixel for pixel.
    """
    got = polygon_alpha(poly_xy, origin_xy, canvas.shape[:2])
    if got is None:
        return
    (x0, y0, x1, y1), alpha = got
    region = canvas[y0:y1, x0:x1]
    if callable(shade):
        xs = np.arange(x0, x1, dtype=np.float32) + np.float32(origin_xy[0])
        ys = np.arange(y0, y1, dtype=np.float32) + np.float32(origin_xy[1])
        xx, yy = np.meshgrid(xs, ys)
        colour = shade(region, xx, yy)
    else:
        colour = np.broadcast_to(np.asarray(shade, dtype=np.float32), region.shape)
    a = (alpha * opacity)[..., None]
    region[...] = region * (1.0 - a) + colour * a
    if mask is not None and class_id is not None:
        mask[y0:y1, x0:x1][alpha >= 0.5] = class_id


def ellipse(cx: float, cy: float, rx: float, ry: float, angle: float, n: int = 24
            ) -> NDArray[np.float64]:
    """(n, 2) polygon of an ellipse with semi-axes rx (along ``angle``) and ry; radians."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    local = np.column_stack([rx * np.cos(t), ry * np.sin(t)])
    return transform(local, cx, cy, angle)


def transform(local_xy: NDArray[np.float64], cx: float, cy: float, angle: float) -> NDArray[np.float64]:
    """Rotate (K, 2) local points by ``angle`` (radians, x towards y) and move them to (cx, cy)."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(local_xy, dtype=np.float64) @ rot.T + [cx, cy]


def rect(length: float, width: float) -> NDArray[np.float64]:
    """(4, 2) local rectangle centred at 0, ``length`` along x."""
    hl, hw = length / 2, width / 2
    return np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]], dtype=np.float64)


def rounded_rect(length: float, width: float, radius: float, n_corner: int = 5) -> NDArray[np.float64]:
    """Local rounded rectangle polygon centred at 0, ``length`` along x."""
    r = min(radius, length / 2, width / 2)
    hl, hw = length / 2 - r, width / 2 - r
    pts = []
    for (cx, cy), a0 in (((hl, -hw), -np.pi / 2), ((hl, hw), 0.0), ((-hl, hw), np.pi / 2),
                         ((-hl, -hw), np.pi)):
        for a in np.linspace(a0, a0 + np.pi / 2, n_corner):
            pts.append((cx + r * np.cos(a), cy + r * np.sin(a)))
    return np.asarray(pts, dtype=np.float64)
