"""Known answers for D_T, the medoid, the covariance, u_i and the uncertain regions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from vlm.consensus import (
    CHI2_2_095,
    medoid_index,
    normalized_uncertainty,
    pairwise_distances,
    peak_region,
    trajectory_distance,
    uncertain_regions,
    waypoint_covariance,
)


def test_chi2_constant_matches_scipy():
    assert CHI2_2_095 == pytest.approx(chi2.ppf(0.95, 2), rel=1e-14)


def test_trajectory_distance_known_answer():
    a = np.zeros((16, 2))
    b = a + np.array([3.0, 4.0])
    assert trajectory_distance(a, b) == pytest.approx(5.0)
    assert trajectory_distance(a, a) == 0.0
    c = a.copy()
    c[3] = [0.0, 16.0]  # one waypoint 16 px away -> mean 1 px
    assert trajectory_distance(a, c) == pytest.approx(1.0)


def test_pairwise_is_symmetric_with_zero_diagonal():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(6, 16, 2))
    d = pairwise_distances(s)
    np.testing.assert_allclose(d, d.T)
    np.testing.assert_array_equal(np.diag(d), 0.0)
    assert d[1, 4] == pytest.approx(trajectory_distance(s[1], s[4]))


def test_medoid_known_answer():
    base = np.zeros((16, 2))
    samples = np.stack([base + [0, 0], base + [10, 0], base + [4, 0], base + [5, 0], base + [100, 0]])
    # mean D_T to the others: 0 -> 29.75, 1 -> 27.75, 2 -> 26.75, 3 -> 26.5, 4 -> 95.25
    assert medoid_index(samples) == 3


def test_medoid_ties_go_to_lowest_index():
    base = np.zeros((16, 2))
    samples = np.stack([base + [1, 0], base + [-1, 0], base + [1, 0], base + [-1, 0]])
    assert medoid_index(samples) == 0
    assert medoid_index(samples[1:]) == 0
    assert medoid_index(samples[:1]) == 0


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 9), st.integers(2, 20), st.integers(0, 2**31 - 1))
def test_medoid_is_the_argmin_of_mean_distance(k, n, seed):
    s = np.random.default_rng(seed).normal(scale=50.0, size=(k, n, 2))
    best = medoid_index(s)
    scores = [sum(trajectory_distance(s[a], s[b]) for b in range(k) if b != a) for a in range(k)]
    assert scores[best] <= min(scores) + 1e-9


def test_covariance_matches_numpy_ddof1():
    s = np.random.default_rng(1).normal(size=(7, 5, 2))
    cov = waypoint_covariance(s)
    for i in range(5):
        np.testing.assert_allclose(cov[i], np.cov(s[:, i, :].T, ddof=1), atol=1e-12)
    with pytest.raises(ValueError):
        waypoint_covariance(s[:1])


@pytest.mark.parametrize("sigma,dist", [(5.0, 100.0), (20.0, 400.0), (1.0, 12.0)])
def test_isotropic_noise_gives_expected_u(sigma, dist):
    rng = np.random.default_rng(42)
    k, n = 6000, 16
    start, target = np.array([0.0, 0.0]), np.array([dist, 0.0])
    t = np.linspace(0, 1, n)[:, None]
    mean = start * (1 - t) + target * t
    samples = mean[None] + rng.normal(0.0, sigma, size=(k, n, 2))
    u = normalized_uncertainty(samples, start, target)
    expected = math.sqrt(CHI2_2_095 * sigma**2) / dist
    assert u[0] == 0.0 and u[-1] == 0.0
    # lambda_max of a K-sample covariance of isotropic noise is sigma^2 (1 + O(1/sqrt(K))).
    np.testing.assert_allclose(u[1:-1], expected, rtol=0.04)


def test_anisotropic_noise_uses_the_largest_eigenvalue():
    rng = np.random.default_rng(3)
    k = 8000
    samples = np.zeros((k, 4, 2))
    # x-spread 2, y-spread 8, and a 45-degree rotated ellipse at waypoint 2
    samples[:, 1, 0] = rng.normal(0, 2.0, k)
    samples[:, 1, 1] = rng.normal(0, 8.0, k)
    a, b = rng.normal(0, 6.0, k), rng.normal(0, 1.0, k)
    samples[:, 2, 0] = (a - b) / math.sqrt(2)
    samples[:, 2, 1] = (a + b) / math.sqrt(2)
    u = normalized_uncertainty(samples, [0, 0], [0, 50.0])
    np.testing.assert_allclose(u[1:3], np.sqrt(CHI2_2_095 * np.array([64.0, 36.0])) / 50.0, rtol=0.04)


def test_identical_collinear_samples_have_zero_uncertainty():
    line = np.column_stack([np.linspace(0, 150, 16), np.linspace(0, 75, 16)])
    samples = np.repeat(line[None], 5, axis=0)
    u = normalized_uncertainty(samples, line[0], line[-1])
    np.testing.assert_array_equal(u, 0.0)


def test_zero_length_query_is_inf_where_samples_disagree():
    s = np.zeros((3, 4, 2))
    s[1, 1] = [1.0, 0.0]
    u = normalized_uncertainty(s, [0, 0], [0, 0])
    assert u[1] == math.inf and u[2] == 0.0 and u[0] == 0.0


def test_uncertain_regions_are_maximal_runs():
    u = np.array([0.0, 0.5, 0.7, 0.1, 0.9, 0.95, 0.2, 0.6, 0.0])
    assert uncertain_regions(u, 0.4) == [(1, 2), (4, 5), (7, 7)]
    assert uncertain_regions(u, 0.95) == []  # strictly greater than tau
    assert uncertain_regions(u, 0.0) == [(1, 7)]


def test_peak_region_holds_the_peak_and_boxes_its_samples():
    u = np.array([0.0, 0.5, 0.7, 0.1, 0.9, 0.95, 0.2, 0.0])
    samples = np.zeros((2, 8, 2))
    samples[0, 4] = [10, 20]
    samples[1, 5] = [30, -5]
    r = peak_region(u, 0.4, samples)
    assert r is not None
    assert (r.first, r.last, r.peak) == (4, 5, 5)
    assert r.u_peak == pytest.approx(0.95)
    assert r.box_xyxy == (0.0, -5.0, 30.0, 20.0)
    assert peak_region(u, 0.99, samples) is None


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        medoid_index(np.zeros((3, 16)))
    with pytest.raises(ValueError):
        normalized_uncertainty(np.full((3, 4, 2), np.nan), [0, 0], [1, 1])
