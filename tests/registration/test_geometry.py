"""Homography conventions: composition order, inversion, resolution conjugation, overlap."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from registration.geometry import (
    compose,
    corner_error_px,
    cycle_error_overlap_px,
    cycle_error_px,
    invert,
    overlap_fraction,
    scaling,
    to_full_resolution,
    to_working_resolution,
)
from scenes.coords import apply_homography
from tests.registration.conftest import similarity


def shift(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]])


def test_compose_maps_right_to_left() -> None:
    # H_a_from_b shifts by (+10, 0); H_b_from_c scales by 2: a point of c goes to b then a
    H_a_from_b, H_b_from_c = shift(10, 0), np.diag([2.0, 2.0, 1.0])
    H_a_from_c = compose(H_a_from_b, H_b_from_c)
    np.testing.assert_allclose(apply_homography(H_a_from_c, [[1.0, 1.0]]), [[12.0, 2.0]])


def test_compose_of_nothing_is_identity_and_normalised() -> None:
    np.testing.assert_array_equal(compose(), np.eye(3))
    assert compose(3.0 * np.eye(3))[2, 2] == 1.0


@settings(max_examples=40, deadline=None)
@given(st.floats(-30, 30), st.floats(0.7, 1.4), st.floats(-200, 200), st.floats(-200, 200),
       st.floats(-1e-4, 1e-4), st.floats(-1e-4, 1e-4))
def test_homography_and_inverse_cancel(angle: float, scale: float, tx: float, ty: float,
                                       p0: float, p1: float) -> None:
    H = similarity(angle, scale, tx, ty, (320, 240), (p0, p1))
    np.testing.assert_allclose(compose(H, invert(H)), np.eye(3), atol=1e-9)
    pts = np.array([[0.0, 0.0], [639.0, 479.0], [100.5, 300.25]])
    np.testing.assert_allclose(apply_homography(invert(H), apply_homography(H, pts)), pts, atol=1e-7)


def test_scaling_matches_the_pixel_centre_model() -> None:
    # a 100 px wide image halved: the outer edge -0.5 stays -0.5, pixel 99.5 edge -> 49.5
    S = scaling(0.5)
    np.testing.assert_allclose(apply_homography(S, [[-0.5, -0.5], [99.5, 99.5]]), [[-0.5, -0.5], [49.5, 49.5]])


@pytest.mark.parametrize("s_ref, s_cur", [(0.5, 0.5), ((0.25, 0.3), (0.5, 0.4))])
def test_working_and_full_resolution_round_trip(s_ref: float, s_cur: float) -> None:
    H = similarity(7.0, 1.05, 30, -12, (400, 300), (1e-5, -2e-5))
    back = to_full_resolution(to_working_resolution(H, s_ref, s_cur), s_ref, s_cur)
    np.testing.assert_allclose(back, H, atol=1e-10)


def test_corner_and_cycle_errors_vanish_for_exact_chains() -> None:
    H_ab, H_bc = similarity(3, 1.01, 20, 5, (320, 240)), similarity(-2, 0.99, -15, 8, (320, 240))
    H_ac = compose(H_ab, H_bc)
    assert corner_error_px(H_ab, H_ab, 640, 480) == 0.0
    assert cycle_error_px(H_ab, H_bc, H_ac, 640, 480) == pytest.approx(0.0, abs=1e-9)
    assert cycle_error_overlap_px(H_ab, H_bc, H_ac, (640, 480), (640, 480)) == pytest.approx(0.0, abs=1e-9)
    # a 2 px shift of the direct estimate shows up as exactly 2 px
    assert cycle_error_px(H_ab, H_bc, compose(shift(2, 0), H_ac), 640, 480) == pytest.approx(2.0)


@pytest.mark.parametrize("dx, expected", [(0, 1.0), (320, 0.5), (480, 0.25), (700, 0.0)])
def test_overlap_fraction_of_shifted_frames(dx: float, expected: float) -> None:
    assert overlap_fraction(shift(dx, 0), (640, 480), (640, 480)) == pytest.approx(expected, abs=1e-6)


def test_overlap_of_a_folding_mapping_is_zero() -> None:
    H = np.array([[1.0, 0, 0], [0, 1, 0], [-0.004, 0, 1]])  # horizon inside the frame
    assert overlap_fraction(H, (640, 480), (640, 480)) == 0.0
