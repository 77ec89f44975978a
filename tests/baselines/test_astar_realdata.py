"""A* on the Aerial Traversability and Planning Dataset (Santos et al., ESWA 2019; GPL-3.0).

Read from ``/work/shared/realdata/cosmonautd_Aerial_traversability`` (skipped when absent;
never copied into the repository). Eight 1000x1000 tiles, each with:

* ``dataset/labels/<tile>.jpg``: binary traversability, stored as JPEG, so thresholded
  at 128 (white = traversable).
* ``dataset/keypoints-reachable/<tile>.jpg`` and ``keypoints-unreachable/<tile>.jpg``:
  black images with 12 white filled discs (~12 px across) marking points. We read a
  keypoint as the centroid of each 8-connected component of the image thresholded at
  128, rounded to the nearest pixel (row, col). As in the dataset authors' experiments
  (their ``experiments.py``: ``itertools.combinations(keypoints, 2)`` over each image),
  every pair of reachable keypoints is a start/goal that must have a path, every pair of
  unreachable keypoints one that must not. The unreachable points lie on
  non-traversable pixels or, on tile 05, in traversable pockets cut off from the rest.

The cost map is 1 on traversable pixels and inf elsewhere; snapping is disabled so a
point on a non-traversable pixel is reported as blocked, and a point in a pocket as
unreachable.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from baselines.astar import plan, prepare
from scenes.records import Status
from tests._paths import REALDATA

ROOT = REALDATA / "cosmonautd_Aerial_traversability" / "dataset"
TILES = [f"aerial{i:02d}" for i in range(1, 9)]
NOT_REACHED = {Status.UNREACHABLE, Status.START_BLOCKED, Status.GOAL_BLOCKED}

pytestmark = pytest.mark.skipif(not ROOT.is_dir(), reason=f"{ROOT} not present")


def read_keypoints(path: Path) -> list[tuple[int, int]]:
    """(row, col) centroids of the white discs of a keypoint image (see the module docstring)."""
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert grey is not None, path
    n, _, stats, centroids = cv2.connectedComponentsWithStats((grey >= 128).astype(np.uint8),
                                                              connectivity=8)
    pts = [(int(round(cy)), int(round(cx))) for (cx, cy), s in zip(centroids[1:], stats[1:],
                                                                   strict=True) if s[4] >= 20]
    return pts


def read_mask(tile: str) -> np.ndarray:
    grey = cv2.imread(str(ROOT / "labels" / f"{tile}.jpg"), cv2.IMREAD_GRAYSCALE)
    assert grey is not None
    return grey >= 128


@pytest.mark.slow
@pytest.mark.parametrize("tile", TILES)
def test_reachable_and_unreachable_keypoints(tile: str):
    free = read_mask(tile)
    grid = prepare(np.where(free, 1.0, np.inf).astype(np.float32))
    reach = read_keypoints(ROOT / "keypoints-reachable" / f"{tile}.jpg")
    unreach = read_keypoints(ROOT / "keypoints-unreachable" / f"{tile}.jpg")
    assert len(reach) == 12 and len(unreach) == 12
    for s, t in itertools.combinations(reach, 2):
        res = plan(grid, s, t, snap_radius=0)
        assert res.status == Status.OK, (tile, s, t, res.reason)
        p = res.path_rc
        assert tuple(p[0]) == s and tuple(p[-1]) == t
        assert free[p[:, 0], p[:, 1]].all(), "path leaves the traversable mask"
        assert np.abs(np.diff(p, axis=0)).max() == 1
    for s, t in itertools.combinations(unreach, 2):
        res = plan(grid, s, t, snap_radius=0)
        assert res.status in NOT_REACHED and res.reason, (tile, s, t)
        assert res.path_rc.shape == (0, 2)
    # Pockets: an unreachable point on a traversable pixel must be found unreachable by search.
    for u in unreach:
        if free[u]:
            res = plan(grid, reach[0], u, snap_radius=0)
            assert res.status == Status.UNREACHABLE and res.expanded > 0, (tile, u)
