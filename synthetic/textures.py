"""Texture sources for the synthetic world: real photographs bundled with scikit-image.

Only images that scikit-image ships inside its wheel are used (``grass``, ``gravel``,
``brick``, ``moon``, ``chelsea``), read from ``skimage.data``'s package folder so no
download (pooch) is ever attempted. Greyscale photographs become zero-mean
"detail" maps that modulate colours; mirrored tiling removes seams.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from scenes.errors import MissingFileError

BUNDLED = ("grass", "gravel", "brick", "moon", "chelsea")


def _data_dir() -> Path:
    import skimage.data

    return Path(skimage.data.__file__).parent


@cache
def photo(name: str) -> NDArray[np.float32]:
    """A bundled photograph as float32 in [0, 1]: (H, W) for grey, (H, W, 3) RGB for colour."""
    path = _data_dir() / f"{name}.png"
    if name not in BUNDLED or not path.is_file():
        raise MissingFileError(path, f"scikit-image bundled photograph {name!r}",
                               "install scikit-image (its wheel ships these images)")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MissingFileError(path, f"decodable scikit-image photograph {name!r}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    out = img.astype(np.float32) / 255.0
    out.setflags(write=False)
    return out


@cache
def detail(name: str, scale: float = 1.0) -> NDArray[np.float32]:
    """Zero-mean, unit-std high-pass of a grey photograph, mirrored to a seamless tile.

    Returns (2H', 2W') float32 where H', W' are the photograph's size times ``scale``.
    """
    img = photo(name)
    if img.ndim == 3:
        img = img.mean(axis=2)
    if scale != 1.0:
        img = np.asarray(cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA),
                         dtype=np.float32)
    low = cv2.GaussianBlur(img, (0, 0), 12)
    hp = img - low
    hp = (hp - hp.mean()) / (hp.std() + 1e-6)
    tile = np.block([[hp, hp[:, ::-1]], [hp[::-1, :], hp[::-1, ::-1]]]).astype(np.float32)
    tile.setflags(write=False)
    return tile


def tiled(tile: NDArray[np.float32], shape: tuple[int, int], rng: np.random.Generator,
          ) -> NDArray[np.float32]:
    """Cover ``shape`` (rows, cols) with a seamless tile at a random offset; float32."""
    th, tw = tile.shape[:2]
    oy, ox = int(rng.integers(0, th)), int(rng.integers(0, tw))
    reps = (shape[0] // th + 2, shape[1] // tw + 2) + ((1,) if tile.ndim == 3 else ())
    big = np.tile(tile, reps)
    return np.ascontiguousarray(big[oy:oy + shape[0], ox:ox + shape[1]])


def smooth_noise(shape: tuple[int, int], cell_px: float, rng: np.random.Generator,
                 ) -> NDArray[np.float32]:
    """Low-frequency noise in about [-1, 1] with features of ~``cell_px`` pixels; (H, W) float32."""
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / cell_px)) + 2), max(2, int(np.ceil(w / cell_px)) + 2)
    coarse = rng.standard_normal((gh, gw)).astype(np.float32)
    coarse = np.asarray(cv2.GaussianBlur(coarse, (0, 0), 0.8), dtype=np.float32)
    up = cv2.resize(coarse, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    up = up[:h, :w]
    return np.clip(up / (up.std() + 1e-6) / 2.5, -1.5, 1.5).astype(np.float32)


@cache
def _grey(name: str) -> NDArray[np.float32]:
    img = photo(name)
    return img.mean(axis=2) if img.ndim == 3 else img


@cache
def fur_patch(size: int, seed: int) -> NDArray[np.float32]:
    """(size, size) float32 fur detail for one animal (cached: agents are drawn every frame)."""
    return fur((size, size), np.random.default_rng(seed))


def fur(shape: tuple[int, int], rng: np.random.Generator) -> NDArray[np.float32]:
    """(H, W) float32 zero-mean detail from the ``chelsea`` cat photograph (animal fur)."""
    img = _grey("chelsea")
    h, w = img.shape
    ph, pw = min(h, max(shape[0], 8)), min(w, max(shape[1], 8))
    y, x = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
    patch = img[y:y + ph, x:x + pw]
    patch = np.asarray(cv2.resize(patch, (shape[1], shape[0]), interpolation=cv2.INTER_AREA),
                       dtype=np.float32)
    return ((patch - patch.mean()) / (patch.std() + 1e-6)).astype(np.float32)
