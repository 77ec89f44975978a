"""check_geometry / judge: plausibility is judged where the pair is observed."""

from __future__ import annotations

import numpy as np

from registration import PairStatus
from registration.config import QualityThresholds
from registration.geometry import image_corners, local_scales
from registration.quality import check_geometry, judge
from tests.registration.conftest import similarity

SIZE = (1000, 750)
THR = QualityThresholds()


def test_similarity_is_plausible() -> None:
    g = check_geometry(similarity(5.0, 1.05, 120.0, -80.0, (500, 375)), SIZE, SIZE, THR)
    assert g.problems == ()
    assert abs(g.scale_min - 1.05) < 1e-6 and abs(g.scale_max - 1.05) < 1e-6 and abs(g.anisotropy - 1) < 1e-6
    assert 0.7 < g.overlap < 1


def test_implausible_scale_and_anisotropy_fail() -> None:
    zoom = check_geometry(similarity(0.0, 3.0, 0.0, 0.0, (500, 375)), SIZE, SIZE, THR)
    assert any("local scale" in p for p in zoom.problems)
    stretch = np.diag([2.0, 1.0, 1.0]) @ np.array([[1, 0, -250.0], [0, 1, 0], [0, 0, 1]])
    aniso = check_geometry(stretch, SIZE, SIZE, THR)
    assert any("anisotropy 2.00" in p for p in aniso.problems)
    status, reason = judge(n_inliers=500, n_matches=600, rmse_work_px=0.5, coverage=0.8, geometry=aniso, thr=THR)
    assert status == PairStatus.FAILED and "anisotropy" in reason


def test_tilted_camera_judged_on_the_overlap_not_the_far_corners() -> None:
    # a strongly tilted view, shifted so that only part of the current frame lands in the
    # reference: the far (unobserved) corners extrapolate to a scale beyond max_scale,
    # while the overlap itself is a plausible view
    H = similarity(0.0, 1.0, 0.0, -420.0, (500, 375), (0.0, 6e-4))
    at_corners = local_scales(H, image_corners(*SIZE))
    assert at_corners.max() > THR.max_scale or (at_corners[:, 0] / at_corners[:, 1]).max() > THR.max_anisotropy
    g = check_geometry(H, SIZE, SIZE, THR)
    assert 0.05 < g.overlap < 0.6
    assert g.problems == (), g.problems
    assert g.scale_max <= THR.max_scale and g.anisotropy <= THR.max_anisotropy
