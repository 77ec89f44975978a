"""Real nadir photos (../shared/realdata): skipped when the folders are absent.

A couple of pairs at a 1000 px working resolution: consecutive frames of a flight
line register ok with a plausible motion; frames with no overlap across the survey's
turns fail with a reason instead of returning a confident wrong homography.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from registration import PairStatus, RegistrationConfig, register_pair
from registration.flightlines import read_exif_latlon, split_flight_lines
from scenes.images import read_rgb
from tests._paths import REALDATA

REAL = REALDATA
BRIGHTON = REAL / "drone_dataset_brighton_beach" / "images"
SENECA = REAL / "odm_data_seneca" / "images"
CFG = RegistrationConfig(working_max_side=1000)


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        pytest.skip(f"real data not present: {folder}")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))


def test_brighton_flight_lines_from_gps() -> None:
    paths = _images(BRIGHTON)
    lines = split_flight_lines(np.array([read_exif_latlon(p) for p in paths]))
    assert [len(line) for line in lines] == [6, 6, 6]


def test_brighton_consecutive_pair_registers_ok() -> None:
    paths = _images(BRIGHTON)
    a, b = read_rgb(paths[0]), read_rgb(paths[1])
    res = register_pair(a, b, config=CFG)
    assert res.status == PairStatus.OK, res.reason
    # the drone flies along the image's y axis: about half a frame height per photo
    centre = np.array([[(a.shape[1] - 1) / 2, (a.shape[0] - 1) / 2, 1.0]]).T
    moved = (res.H_ref_from_cur @ centre).ravel()
    shift = moved[:2] / moved[2] - centre[:2, 0]
    assert 0.25 * a.shape[0] < abs(shift[1]) < 0.75 * a.shape[0]
    assert 0.4 < res.overlap < 0.8


def test_brighton_frames_without_overlap_fail() -> None:
    paths = _images(BRIGHTON)
    res = register_pair(read_rgb(paths[0]), read_rgb(paths[-1]), config=CFG)  # first vs last line, ~85 m apart
    assert res.status == PairStatus.FAILED and res.reason
    assert np.all(np.isnan(res.H_ref_from_cur))


def test_seneca_nir_pair_in_a_flight_line_registers_ok() -> None:
    paths = _images(SENECA)
    res = register_pair(read_rgb(paths[4]), read_rgb(paths[5]), config=CFG)
    assert res.status == PairStatus.OK, res.reason


def test_seneca_bare_field_pair_registers_after_the_clahe_retry() -> None:
    """IMG_0505 -> IMG_0506: the second frame is bare, low-contrast field (crop rows).
    The plain attempt fails; the CLAHE retry registers it with the flight's usual motion
    (about 1300-1800 px between photos ~33 m apart, mostly along -y)."""
    paths = _images(SENECA)
    a, b = read_rgb(paths[5]), read_rgb(paths[6])
    res = register_pair(a, b, config=CFG)
    assert res.status == PairStatus.OK, res.reason
    assert res.details["clahe"] is True and res.details["first_attempt"]
    centre = np.array([[(a.shape[1] - 1) / 2, (a.shape[0] - 1) / 2, 1.0]]).T
    moved = (res.H_ref_from_cur @ centre).ravel()
    shift = moved[:2] / moved[2] - centre[:2, 0]
    assert -2000 < shift[1] < -1100 and abs(shift[0]) < 800
    off = register_pair(a, b, config=RegistrationConfig(working_max_side=1000, clahe_below=0))
    assert off.status == PairStatus.FAILED


def test_a_weak_pair_in_deep_shadow_is_registered_again_on_clahe_frames() -> None:
    """A Brighton photo darkened to 30 % (a frame in a canopy shadow) and a crop of it moved
    by (20, 8) px: the plain keypoints give a weak result (with ``min_inliers_ok`` 100), and
    CLAHE finds the shadowed ground's texture, which makes the pair ok with many more inliers
    (``clahe_weak``, the default); without it the weak result is kept (``clahe_below`` 0: the
    low-contrast retry is off, so that only ``clahe_weak`` decides)."""
    import cv2

    from registration.config import QualityThresholds

    _images(BRIGHTON)
    g = cv2.resize(read_rgb(BRIGHTON / "DJI_0025.JPG"), (1000, 562), interpolation=cv2.INTER_AREA).astype(np.float32)
    a, b = ((g[y:y + 480, x:x + 640] * 0.3 + 10).astype(np.uint8) for x, y in ((50, 50), (70, 58)))
    quality = QualityThresholds(min_inliers_ok=100)
    plain = register_pair(a, b, config=RegistrationConfig(quality=quality, clahe_below=0, clahe_weak=False))
    assert plain.status == PairStatus.WEAK and "inliers < 100" in plain.reason and not plain.details["clahe"]
    res = register_pair(a, b, config=RegistrationConfig(quality=quality, clahe_below=0))
    assert res.status == PairStatus.OK and res.details["clahe"] is True, res.reason
    assert res.n_inliers > 3 * plain.n_inliers and res.details["first_attempt"] == plain.reason
    np.testing.assert_allclose(res.H_ref_from_cur[:2, 2], [20.0, 8.0], atol=0.1)


def _clustered_pair(H_true: np.ndarray, frac: float) -> tuple[np.ndarray, np.ndarray]:
    """A 640x480 crop of a real Brighton photo and the same ground seen through ``H_true``
    (ref px <- cur px), both flat dark outside a top-left window of ``frac`` of the frame (a
    canopy shadow or water with no keypoints)."""
    import cv2

    _images(BRIGHTON)
    g = cv2.resize(read_rgb(BRIGHTON / "DJI_0025.JPG"), (1000, 562), interpolation=cv2.INTER_AREA)
    at = np.array([[1.0, 0, 60], [0, 1.0, 40], [0, 0, 1]])  # ref px -> photo px
    a = cv2.warpPerspective(g, at, (640, 480), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    b = cv2.warpPerspective(g, at @ H_true, (640, 480), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    side = np.sqrt(frac)
    for im in (a, b):
        keep = np.zeros(im.shape[:2], bool)
        keep[:int(480 * side), :int(640 * side)] = True
        im[~keep] = 25
    return a, b


def test_clustered_inliers_take_the_affine_and_keep_the_corners() -> None:
    """Where the inliers cover a fifth of the frame, the homography's perspective terms fit
    noise and the far corners swing (measured 1.52 px corner error); the affine of the same
    inliers fits them as well and is kept (0.39 px). Where the perspective is real within
    the inliers, the affine fits them worse and the homography stays."""
    from registration.geometry import corner_error_px

    th = np.deg2rad(1.0)
    rigid = np.array([[np.cos(th), -np.sin(th), 14.0], [np.sin(th), np.cos(th), 6.0], [0, 0, 1]])
    a, b = _clustered_pair(rigid, 0.2)
    plain = register_pair(a, b, config=RegistrationConfig(affine_below_coverage=0))
    res = register_pair(a, b)
    assert plain.ok and res.ok, (plain.reason, res.reason)
    assert "clustered_inliers" not in plain.details
    assert res.details["clustered_inliers"].endswith("-> affine") and "+affine" in res.method
    e_plain, e_res = (corner_error_px(r.H_ref_from_cur, rigid, 640, 480) for r in (plain, res))
    assert e_res < 0.6 and e_res < 0.5 * e_plain, (e_res, e_plain)
    # estimator rho has no affine variant: the rule stands aside, the homography is kept
    rho = register_pair(a, b, config=RegistrationConfig(estimator="rho"))
    assert rho.usable and "clustered_inliers" not in rho.details and "+affine" not in rho.method
    tilted = rigid @ np.array([[1, 0, 0], [0, 1, 0], [4e-4, 2e-4, 1.0]])
    a, b = _clustered_pair(tilted, 0.2)
    res = register_pair(a, b)
    assert res.ok and "least-squares homography" in res.details["clustered_inliers"], res.details.get("clustered_inliers")
    assert corner_error_px(res.H_ref_from_cur, tilted, 640, 480) < 2.0


def test_brighton_affine_model_closes_a_low_overlap_triple_more_consistently() -> None:
    """DJI_0019, DJI_0020, DJI_0021 (forest line, ~14 m per photo): (t, t+2) overlaps
    ~27 % and its matches sit on the road in one corner of the strip. The gimbal holds
    the attitude, so the exact ground motion is affine (registration.motion); the
    homography's two extra parameters extrapolate from that corner across the strip."""
    import dataclasses

    from registration.geometry import cycle_error_overlap_px
    from registration.motion import pair_model, read_attitude

    paths = _images(BRIGHTON)[1:4]
    imgs = [read_rgb(p) for p in paths]
    att = [read_attitude(p) for p in paths]
    assert pair_model(att[0], att[2], 0.5)[0] == "affine"
    size = (imgs[0].shape[1], imgs[0].shape[0])
    cycle = {}
    for model in ("affine", "homography"):
        # the homography as such: not the affine its clustered inliers would take
        cfg = dataclasses.replace(CFG, model=model, affine_below_coverage=0)
        ab, bc, ac = (register_pair(imgs[i], imgs[j], config=cfg) for i, j in ((0, 1), (1, 2), (0, 2)))
        assert ab.ok and bc.ok and ac.usable, (ab.reason, bc.reason, ac.reason)
        cycle[model] = cycle_error_overlap_px(ab.H_ref_from_cur, bc.H_ref_from_cur, ac.H_ref_from_cur, size, size)
    # measured 3.7 px (affine) vs 10.1 px (homography), full-resolution px over the a-c overlap
    assert cycle["affine"] < 0.6 * cycle["homography"], cycle
