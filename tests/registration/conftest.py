"""Fixtures of the registration tests: textured images with known homographies."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray
from skimage import data


@pytest.fixture(scope="session")
def texture() -> NDArray[np.uint8]:
    """(900, 1200, 3) uint8 RGB texture made of real photographs (skimage.data), sharp
    everywhere so that any crop has features."""
    tiles = [data.astronaut(), data.coffee(), data.chelsea(), data.rocket()]
    tiles = [cv2.resize(t, (600, 450), interpolation=cv2.INTER_AREA) for t in tiles]
    big = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
    grav = cv2.resize(data.gravel(), (1200, 900), interpolation=cv2.INTER_AREA)
    return np.clip(0.75 * big + 0.25 * grav[..., None], 0, 255).astype(np.uint8)


def similarity(angle_deg: float, scale: float, tx: float, ty: float, centre: tuple[float, float],
               persp: tuple[float, float] = (0.0, 0.0)) -> NDArray[np.float64]:
    """3x3 homography: rotation/scale about ``centre``, then a shift, plus perspective terms."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a) * scale, np.sin(a) * scale
    M = np.array([[c, -s, tx], [s, c, ty], [persp[0], persp[1], 1.0]])
    C = np.array([[1, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1.0]])
    H = C @ M @ np.linalg.inv(C)
    return H / H[2, 2]


def crop_pair(tex: NDArray[np.uint8], H_ref_from_cur: NDArray[np.float64], size: tuple[int, int],
              offset: tuple[int, int] = (150, 120)) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """A reference crop of ``tex`` and a current image with ``cur(x) = ref(H x)``."""
    w, h = size
    T = np.array([[1, 0, offset[0]], [0, 1, offset[1]], [0, 0, 1.0]])
    ref = cv2.warpPerspective(tex, T, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    cur = cv2.warpPerspective(tex, T @ H_ref_from_cur, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    return ref, cur
