"""Known answers and invariants of the path metrics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval.metrics import METRICS, resample_batch, score_batch, score_pair
from scenes.errors import DataFormatError
from scenes.trajectory import resample_polyline


@pytest.mark.parametrize("offset", [0.5, 3.0, 40.0])
def test_parallel_offset_lines(offset: float) -> None:
    a = np.array([[0.0, 0.0], [100.0, 0.0]])
    b = a + [0.0, offset]
    s = score_pair(a, b)
    for v in (s.ade, s.mid_ade, s.chamfer, s.hausdorff, s.fde):
        assert v == pytest.approx(offset, abs=1e-9)
    assert s.length_ratio == pytest.approx(1.0)


def test_self_is_zero_and_resampling_independent() -> None:
    a = np.array([[0.0, 0.0], [10.0, 5.0], [30.0, 5.0], [30.0, 40.0]])
    assert score_pair(a, a).as_dict() == {k: 0.0 for k in METRICS} | {"length_ratio": 1.0}
    # same geometry, extra vertices at segment midpoints and a repeated vertex
    mids = (a[:-1] + a[1:]) / 2
    dense = np.vstack([a[0], mids[0], a[1], a[1], mids[1], a[2], mids[2], a[3]])
    s = score_pair(a, dense)
    assert s.ade == pytest.approx(0.0, abs=1e-9)
    assert s.hausdorff == pytest.approx(0.0, abs=1e-9)
    assert s.length_ratio == pytest.approx(1.0)


def test_hand_computed_l_shape() -> None:
    # m=3: pred (0,0),(5,0),(10,0); ref (0,0),(0,5)... ref length 10 -> points (0,0),(0,5),(0,10)
    pred = np.array([[0.0, 0.0], [10.0, 0.0]])
    ref = np.array([[0.0, 0.0], [0.0, 10.0]])
    s = score_pair(pred, ref, m=3)
    d1, d2 = np.hypot(5, 5), np.hypot(10, 10)
    assert s.ade == pytest.approx((0 + d1 + d2) / 3)
    assert s.mid_ade == pytest.approx(d1)
    assert s.fde == pytest.approx(d2)
    # nearest distances from pred points to ref set: 0, 5, 10 (both directions, symmetric shape)
    assert s.chamfer == pytest.approx(5.0)
    assert s.hausdorff == pytest.approx(10.0)


paths = st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500)), min_size=2, max_size=12).map(np.array)


@settings(max_examples=60, deadline=None)
@given(paths, paths)
def test_symmetry_and_reversal(a: np.ndarray, b: np.ndarray) -> None:
    ab, ba = score_pair(a, b), score_pair(b, a)
    assert ab.chamfer == pytest.approx(ba.chamfer, abs=1e-7)
    assert ab.hausdorff == pytest.approx(ba.hausdorff, abs=1e-7)
    assert ab.ade == pytest.approx(ba.ade, abs=1e-7)
    rev = score_pair(a[::-1], b[::-1])
    assert rev.chamfer == pytest.approx(ab.chamfer, abs=1e-6)
    assert rev.hausdorff == pytest.approx(ab.hausdorff, abs=1e-6)
    assert ab.chamfer <= ab.hausdorff + 1e-9


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(paths, paths), min_size=1, max_size=20), st.integers(3, 24))
def test_batch_equals_per_pair(pairs: list, m: int) -> None:
    preds, refs = [p for p, _ in pairs], [r for _, r in pairs]
    batch = score_batch(preds, refs, m=m, chunk=7)
    for i, (p, r) in enumerate(pairs):
        one = score_pair(p, r, m=m)
        for name in METRICS:
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(one, name), rtol=1e-9,
                                       atol=1e-6, equal_nan=True)


def test_resample_batch_matches_scenes_resampler_with_repeats() -> None:
    rng = np.random.default_rng(3)
    items = [rng.normal(size=(n, 2)) * 50 for n in (2, 3, 7, 30)]
    items.append(np.array([[1.0, 1.0], [1.0, 1.0], [4.0, 5.0], [4.0, 5.0]]))  # repeated points
    items.append(np.array([[2.0, 3.0], [2.0, 3.0]]))  # zero length
    xy, length = resample_batch(items, 9)
    for q, a in enumerate(items):
        np.testing.assert_allclose(xy[q], resample_polyline(a, 9), atol=1e-9)
    assert length[-1] == 0.0
    assert np.isnan(score_pair(items[0], items[-1]).length_ratio)


def test_bad_inputs() -> None:
    with pytest.raises(DataFormatError, match="not finite"):
        score_pair([[0, 0], [np.nan, 1]], [[0, 0], [1, 1]])
    with pytest.raises(DataFormatError, match="not finite"):
        score_batch([np.array([[0, 0], [1, np.inf]])], [np.array([[0, 0], [1, 1]])])
    with pytest.raises(DataFormatError, match="at least 2"):
        score_pair([[0, 0]], [[0, 0], [1, 1]])
    with pytest.raises(DataFormatError, match="m must be"):
        score_pair([[0, 0], [1, 0]], [[0, 0], [1, 1]], m=2)
    with pytest.raises(DataFormatError, match="align"):
        score_batch([np.zeros((2, 2))], [])


def test_batch_of_no_pairs_is_empty() -> None:
    from eval.metrics import score_batch

    s = score_batch([], [], 16)
    assert all(len(v) == 0 for v in s.as_dict().values())
