"""Keep-masks for registration: moving objects and image borders excluded.

Convention (OpenCV feature masks): nonzero = pixel usable for matching. Moving objects
(the UGV, people, vehicles, animals) violate the static-scene assumption of a
homography, so their annotated shapes are cut out, grown by a margin.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray


def keep_mask(shape_hw: tuple[int, int], exclude: NDArray[np.bool_] | None = None, *,
              dilate_px: int = 0) -> NDArray[np.uint8]:
    """(H, W) uint8 keep-mask (255 usable, 0 excluded) from an exclusion mask.

    Args:
        shape_hw: (height, width) of the frame.
        exclude: (H, W) bool/uint8, nonzero = moving object (None: nothing excluded).
        dilate_px: grow the exclusion by this many pixels (shadows, annotation slack).
    """
    out = np.full(shape_hw, 255, np.uint8)
    if exclude is None:
        return out
    ex = np.asarray(exclude) != 0
    if ex.shape != tuple(shape_hw):
        raise ValueError(f"exclusion mask has shape {ex.shape}, expected {tuple(shape_hw)}")
    if dilate_px > 0 and ex.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        ex = cv2.dilate(ex.astype(np.uint8), k) > 0
    out[ex] = 0
    return out


def moving_object_mask(label_json: str | Path, labels: Iterable[str], *, dilate_px: int = 15,
                       point_radius_px: float = 20.0) -> NDArray[np.uint8]:
    """Keep-mask of a LabelMe-annotated frame with the shapes of ``labels`` cut out.

    Uses ``scenes.labelme.rasterize`` (points become discs of ``point_radius_px``, e.g.
    the UGV marker); other labels are ignored. Returns (imageHeight, imageWidth) uint8.
    """
    from costmaps.rasterize import rasterize

    names = ["__static__", *labels]
    cls = rasterize(label_json, names, unknown="ignore", point_radius_px=point_radius_px)
    return keep_mask(cls.shape, cls > 0, dilate_px=dilate_px)
