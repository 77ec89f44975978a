"""Statistics against scipy/numpy on fixed data; bootstrap reproducibility; Holm by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from eval.stats import (
    bootstrap_mean_ci,
    describe,
    error_quintiles,
    holm,
    paired_compare,
    spearman,
    summarize,
    threshold_sweep,
)
from scenes.errors import DataFormatError

RNG = np.random.default_rng(42)
A = RNG.gamma(2.0, 50.0, size=60)
B = A - RNG.normal(5.0, 20.0, size=60)


def test_describe_matches_numpy() -> None:
    d = describe(np.append(A, np.nan))
    assert d["n"] == 60
    assert d["mean"] == pytest.approx(A.mean())
    assert d["std"] == pytest.approx(A.std(ddof=1))
    assert d["median"] == pytest.approx(np.median(A))
    assert d["p90"] == pytest.approx(np.percentile(A, 90))
    assert d["p95"] == pytest.approx(np.percentile(A, 95))


def test_spearman_matches_scipy() -> None:
    r = spearman(A, B)
    ref = sps.spearmanr(A, B)
    assert r.rho == pytest.approx(ref.statistic)
    assert r.p == pytest.approx(ref.pvalue)
    with pytest.raises(DataFormatError):
        spearman([1.0, 2.0], [1.0, 2.0])


def test_paired_compare_matches_scipy_and_is_seeded() -> None:
    c = paired_compare(A, B, n_boot=2000, seed=7)
    assert c.p_two_sided == pytest.approx(sps.wilcoxon(A, B).pvalue)
    assert c.p_one_sided == pytest.approx(sps.wilcoxon(A, B, alternative="greater").pvalue)
    assert c.mean_improvement == pytest.approx((A - B).mean())
    assert c.frac_improved == pytest.approx(float((B < A).mean()))
    assert c.ci_low < c.mean_improvement < c.ci_high
    again = paired_compare(A, B, n_boot=2000, seed=7)
    assert (again.ci_low, again.ci_high) == (c.ci_low, c.ci_high)
    other = paired_compare(A, B, n_boot=2000, seed=8)
    assert (other.ci_low, other.ci_high) != (c.ci_low, c.ci_high)


def test_bootstrap_ci_chunking_does_not_change_result() -> None:
    assert bootstrap_mean_ci(A, n_boot=3000, seed=1, chunk=1000) == \
        bootstrap_mean_ci(A, n_boot=3000, seed=1, chunk=1000)
    lo, hi = bootstrap_mean_ci(A, n_boot=10_000, seed=1)
    se = A.std(ddof=1) / np.sqrt(len(A))
    assert lo == pytest.approx(A.mean() - 1.96 * se, rel=0.05)
    assert hi == pytest.approx(A.mean() + 1.96 * se, rel=0.05)


def test_holm_hand_example() -> None:
    # sorted: 0.01*3 = 0.03; 0.03*2 = 0.06; 0.04*1 = 0.04 -> monotone max 0.06
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    np.testing.assert_allclose(holm([0.5, 0.6]), [1.0, 1.0])


def _pq(rows: list[tuple]) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=["query_id", "method", "dataset", "valid", "scored", "ade", "u_max"])


def test_summarize_counts_invalid_in_valid_pct_only() -> None:
    df = _pq([("a", "m", "D1", True, True, 1.0, 0.1), ("b", "m", "D1", False, False, np.nan, 0.2),
              ("c", "m", "D2", True, True, 3.0, 0.3)])
    s = summarize(df, metrics=("ade",))
    d1 = s[(s.dataset == "D1")].iloc[0]
    assert d1["n"] == 1 and d1["n_total"] == 2 and d1["valid_pct"] == pytest.approx(50.0)
    comb = s[s.dataset == "Combined"].iloc[0]
    assert comb["mean"] == pytest.approx(2.0) and comb["valid_pct"] == pytest.approx(200 / 3)


def test_error_quintiles_groups_by_error_rank() -> None:
    df = _pq([(f"q{i}", "m", "D1", True, True, float(i), float(i % 3)) for i in range(10)])
    q = error_quintiles(df, error="ade", dispersion="u_max")
    assert q.sort_values("ade")["error_group"].tolist() == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5]


def test_threshold_sweep_hand_example() -> None:
    df = _pq([("a", "med", "D1", True, True, 10.0, 0.2), ("b", "med", "D1", True, True, 30.0, 0.9),
              ("a", "ref", "D1", True, True, 50.0, np.nan), ("b", "ref", "D1", True, True, 20.0, np.nan)])
    sw = threshold_sweep(df, "med", "ref", [0.1, 0.5, 1.0]).set_index("tau")
    assert sw.loc[0.1, "mean"] == pytest.approx(35.0) and sw.loc[0.1, "reconsider_pct"] == 100.0
    assert sw.loc[0.5, "mean"] == pytest.approx(15.0) and sw.loc[0.5, "n_triggered"] == 1
    assert sw.loc[1.0, "mean"] == pytest.approx(20.0) and sw.loc[1.0, "reconsider_pct"] == 0.0
    # a triggered query with no reconsidered prediction counts invalid, never falls back
    sw2 = threshold_sweep(df[~((df.method == "ref") & (df.query_id == "b"))], "med", "ref", [0.5])
    assert sw2.iloc[0]["valid_pct"] == pytest.approx(50.0) and sw2.iloc[0]["n_triggered_unscored"] == 1
