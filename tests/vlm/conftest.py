"""Fixtures for the vlm tests: a small synthetic aerial frame and queries on it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scenes.frames import PlanningQuery
from scenes.images import write_rgb


def draw_frame(h: int = 360, w: int = 640, seed: int = 0) -> np.ndarray:
    """Green ground, a brown trail and a blue pond; deterministic."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (70, 120, 50)
    img += rng.integers(0, 20, size=img.shape, dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    img[np.abs(yy - (0.3 * xx + 80)) < 14] = (150, 120, 80)
    img[(yy - 250) ** 2 + (xx - 450) ** 2 < 40**2] = (40, 70, 160)
    return img


@pytest.fixture()
def frame_path(tmp_path: Path) -> Path:
    return write_rgb(tmp_path / "frames" / "f001.png", draw_frame())


def make_queries(image: Path, n: int = 3, flight: str = "T") -> list[PlanningQuery]:
    qs = []
    for i in range(n):
        start = np.array([40.0 + 10 * i, 90.0 + 5 * i])
        target = np.array([560.0 - 15 * i, 250.0 - 20 * i])
        qs.append(PlanningQuery(f"{flight}/f{i:03d}/1", flight, f"f{i:03d}", 1, start, target,
                                image_path=image))
    return qs


@pytest.fixture()
def queries(frame_path: Path) -> list[PlanningQuery]:
    return make_queries(frame_path)
