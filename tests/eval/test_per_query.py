"""Scores are per query (issue 29, item 1): one prediction cannot move another query's
numbers, far-out coordinates make a prediction invalid, non-finite errors never vanish
from a summary silently."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from eval.metrics import METRICS, BatchScores, score_batch, score_pair
from eval.scoring import (
    FRAME_BOUND_MULTIPLE,
    ScoreConfig,
    SourcedPrediction,
    out_of_frame,
    read_per_query,
    score_records,
)
from eval.tables import summary_table
from scenes.errors import DataFormatError
from scenes.records import PredictionRecord, ReferenceRecord

EXTREMES = [1e12, 1e20, 1e300, float("nan"), float("inf"), float("-inf")]
FINITE_EXTREMES = [v for v in EXTREMES if np.isfinite(v)]
PERTURBED = 3


def _pairs(n: int = 40, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Random-walk references (20-60 points) on a 960x540 frame and noisy 16-point
    predictions: the scoring benchmark's pairs."""
    from benchmarks.scoring import make_pairs

    return make_pairs(n, seed)


def _far(v: float) -> np.ndarray:
    return np.array([[v, v], [-v, v]])  # the record


def _assert_rows_identical(a: BatchScores, ia: list[int], b: BatchScores, ib: list[int]) -> None:
    for name in METRICS:
        x, y = getattr(a, name)[ia], getattr(b, name)[ib]
        assert np.array_equal(x, y), (name, np.flatnonzero(x != y), np.abs(x - y).max())


# ---------------------------------------------------------------- (a) one prediction, others unmoved

@pytest.mark.parametrize("v", FINITE_EXTREMES)
def test_an_extreme_prediction_leaves_every_other_pair_bit_identical(v: float) -> None:
    preds, refs = _pairs()
    base = score_batch(preds, refs)
    perturbed = list(preds)
    perturbed[PERTURBED] = _far(v)
    got = score_batch(perturbed, refs, chunk=7)
    others = [i for i in range(len(preds)) if i != PERTURBED]
    _assert_rows_identical(got, others, base, others)
    # nor does dropping it (every later pair moves up one place), nor scoring a pair alone
    dropped = score_batch([preds[i] for i in others], [refs[i] for i in others])
    _assert_rows_identical(dropped, list(range(len(others))), base, others)
    for i in (0, PERTURBED + 1, len(preds) - 1):
        _assert_rows_identical(score_batch([preds[i]], [refs[i]]), [0], base, [i])


def _records(preds: list[np.ndarray], refs: list[np.ndarray]
             ) -> tuple[list[SourcedPrediction], list[ReferenceRecord]]:
    ref_recs = [ReferenceRecord(f"D1/f{q:03d}/1", "D1", f"f{q:03d}", "pathguide", r)
                for q, r in enumerate(refs)]
    pred_recs = [SourcedPrediction(PredictionRecord(f"D1/f{q:03d}/1", "astar", "ok", None, p),
                                   Path("plan_astar/astar_D1.jsonl"), q + 1)
                 for q, p in enumerate(preds)]
    return pred_recs, ref_recs


@pytest.mark.parametrize("policy", ["exclude", "straight"])
@pytest.mark.parametrize("v", EXTREMES)
def test_an_extreme_prediction_is_invalid_and_moves_no_other_query(v: float, policy: str) -> None:
    preds, refs = _pairs()
    config = ScoreConfig(invalid=policy)
    base = score_records(*_records(preds, refs), config).per_query
    perturbed = list(preds)
    perturbed[PERTURBED] = _far(v)
    run = score_records(*_records(perturbed, refs), config)
    got = run.per_query
    others = np.arange(len(preds)) != PERTURBED
    for name in METRICS:
        x, y = got[name].to_numpy()[others], base[name].to_numpy()[others]
        assert np.isfinite(y).all() and (x == y).all(), name
    assert (got[others].drop(columns=list(METRICS)).fillna(-1)
            == base[others].drop(columns=list(METRICS)).fillna(-1)).all().all()
    row = got.iloc[PERTURBED]
    assert row["status"] == "invalid" and not row["valid"]
    assert re.search(r"waypoint \d+ .*(not finite|outside the frame)", row["reason"]), row["reason"]
    assert any(n.startswith("astar: predictions with a point that is not finite") and ": 1;" in n
               for n in run.notes)
    if policy == "exclude":
        assert not row["scored"] and all(np.isnan(row[name]) for name in METRICS)
    else:  # scored as the straight start-target segment, like any invalid prediction
        assert row["scored"] and row["substituted"]
        straight = score_pair(refs[PERTURBED][[0, -1]], refs[PERTURBED])
        for name in METRICS:
            assert row[name] == pytest.approx(getattr(straight, name), rel=1e-12)


def test_frame_bound() -> None:
    ref = np.array([[100.0, 100.0], [900.0, 500.0]])  # frame estimate: (0, 0)-(900, 500), diag 1030
    diag = np.hypot(900, 500)
    inside = [[-50.0, 20.0], [1900.0, 600.0], [900.0 + FRAME_BOUND_MULTIPLE * diag * 0.99, 500.0]]
    assert out_of_frame(np.array(inside), ref) is None
    far = np.array([[0.0, 0.0], [900.0 + FRAME_BOUND_MULTIPLE * diag * 1.01, 500.0]])
    assert "waypoint 1 " in str(out_of_frame(far, ref))
    # a reference near the origin: the estimated diagonal is floored at 1000 px
    assert out_of_frame(np.array([[0.0, 0.0], [9000.0, 0.0]]), np.array([[1.0, 1.0], [5.0, 5.0]])) is None


# ---------------------------------------------------------------- (b) batch == per pair

def _random_pairs(seed: int) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Pairs of 2-150 points, spans from 1e-2 to 1e12 px in random order, repeated
    points, a zero-length reference; and each pair's coordinate scale."""
    rng = np.random.default_rng(seed)
    preds, refs, scales = [], [], []
    for q in range(80):
        scale = 10.0 ** rng.uniform(-2, 12)
        origin = rng.uniform(-1, 1, 2) * scale * rng.choice([0.0, 1.0, 100.0])
        n_p, n_r = int(rng.integers(2, 40)), int(rng.integers(2, 150))
        ref = origin + np.cumsum(rng.normal(0, scale, (n_r, 2)), axis=0)
        pred = origin + np.cumsum(rng.normal(0, scale, (n_p, 2)), axis=0)
        if q % 7 == 0:
            ref = np.repeat(ref, 2, axis=0)  # every point twice
        if q == 11:
            ref = np.repeat(ref[:1], 3, axis=0)  # zero length
        preds.append(pred)
        refs.append(ref)
        scales.append(max(np.abs(pred).max(), np.abs(ref).max()))
    return preds, refs, np.array(scales)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batch_equals_per_pair_across_scales(seed: int) -> None:
    preds, refs, scales = _random_pairs(seed)
    for m in (3, 16):
        batch = score_batch(preds, refs, m=m, chunk=13)
        for q, (p, r) in enumerate(zip(preds, refs, strict=True)):
            one = score_pair(p, r, m=m)
            for name in METRICS[:5]:
                assert abs(getattr(batch, name)[q] - getattr(one, name)) <= 1e-12 * scales[q], (q, name)
            # the same sequential arc length as scenes.trajectory: exactly equal
            assert np.array_equal(batch.length_ratio[q], one.length_ratio, equal_nan=True), q


def test_known_answers_inside_a_mixed_batch() -> None:
    """A translated copy (with extra collinear vertices) is at ADE = Mid-ADE = FDE = |shift|."""
    rng = np.random.default_rng(5)
    preds, refs, shifts = [], [], []
    for q in range(30):
        scale = 10.0 ** (q % 10)  # 1 px .. 1e9 px paths side by side
        ref = np.cumsum(rng.normal(0, scale, (int(rng.integers(2, 50)), 2)), axis=0)
        shift = rng.normal(0, scale, 2)
        mids = (ref[:-1] + ref[1:]) / 2
        dense = np.empty((2 * len(ref) - 1, 2))
        dense[0::2], dense[1::2] = ref, mids
        preds.append(dense + shift)
        refs.append(ref)
        shifts.append(np.hypot(*shift))
    batch = score_batch(preds, refs)
    for q, d in enumerate(shifts):
        for name in ("ade", "mid_ade", "fde"):
            assert getattr(batch, name)[q] == pytest.approx(d, rel=1e-9), (q, name)
        assert batch.length_ratio[q] == pytest.approx(1.0, rel=1e-12)


# ---------------------------------------------------------------- (c) non-finite summaries

def test_non_finite_errors_are_refused_not_averaged() -> None:
    preds, refs = _pairs(6)
    refs[2] = refs[2] * 1e200  # a finite reference whose distances overflow float64
    preds[2] = refs[2] * 1.5
    with pytest.raises(DataFormatError, match=r"1 scored rows have errors that are not finite, "
                                              r"first query 'D1/f002/1' method 'astar'"):
        score_records(*_records(preds, refs))


def test_undefined_length_ratio_is_reported() -> None:
    preds, refs = _pairs(6)
    refs[4] = np.repeat(refs[4][:1], 5, axis=0)
    run = score_records(*_records(preds, refs))
    assert np.isnan(run.per_query["length_ratio"].iloc[4])
    assert np.isfinite(run.per_query["ade"]).all()
    assert any("1 scored rows have a zero-length reference" in n for n in run.notes)


def test_per_query_csv_with_inf_errors_is_refused(tmp_path: Path) -> None:
    preds, refs = _pairs(4)
    df = score_records(*_records(preds, refs)).per_query.copy()
    path = tmp_path / "per_query.csv"
    df.to_csv(path, index=False)
    assert len(read_per_query(path)) == 4
    df.loc[1, "ade"] = np.inf
    df.to_csv(path, index=False)
    with pytest.raises(DataFormatError, match=r"1 scored rows have ade inf .*'D1/f001/1'"):
        read_per_query(path)
    df.loc[1, "ade"] = 1.0
    df.loc[2, "length_ratio"] = -np.inf
    df.to_csv(path, index=False)
    with pytest.raises(DataFormatError, match=r"length_ratio -inf"):
        read_per_query(path)


@pytest.mark.parametrize("v", [1e20, 1e300])
def test_summary_of_a_run_with_a_far_prediction(v: float) -> None:
    preds, refs = _pairs(10)
    clean = score_records(*_records(preds, refs)).per_query
    preds[PERTURBED] = _far(v)
    df = score_records(*_records(preds, refs)).per_query
    md = summary_table(df).to_markdown()
    assert not re.search(r"\d{12}", md) and "inf" not in md, md
    table = summary_table(df)
    headers = [c.header for c in table.columns]
    row = dict(zip(headers, next(r for r in table.rows if r[:2] == ("astar", "D1")), strict=True))
    assert row["n"] == 10 and row["Valid (%)"] == pytest.approx(90.0)
    kept = clean.drop(index=PERTURBED)
    assert row["ADE mean"] == pytest.approx(kept["ade"].mean(), rel=1e-12)
    assert all(np.isfinite(float(x)) for k, x in row.items() if k not in ("Method", "Dataset"))
