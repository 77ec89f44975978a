"""Zero-shot model selection: the best model on the shared valid queries, Valid % counted,
two-sided p-values with their own Holm adjustment."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from eval import tables as T
from eval.stats import select_best
from scenes.errors import ConfigError

N, N_EASY = 50, 5  # the first 10 % of the queries are easy: small ADE for everyone
MODELS = {"easy_det": "Easy-only", "a_det": "A", "b_det": "B", "none_det": "Never valid"}


def _frame(seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    easy = np.arange(N) < N_EASY
    base = np.where(easy, 2.0, 40.0)  # per-query difficulty
    ade = {"easy_det": base * 0.5 + rng.uniform(0, 0.2, N),  # best of all on the easy queries
           "a_det": base * 1.2 + rng.uniform(0, 5, N),
           "b_det": base * 1.0 + rng.uniform(0, 5, N),
           "none_det": np.full(N, np.nan)}
    valid = {"easy_det": easy, "a_det": np.ones(N, bool), "b_det": np.ones(N, bool),
             "none_det": np.zeros(N, bool)}
    rows = []
    for m in MODELS:
        for q in range(N):
            v = bool(valid[m][q])
            e = float(ade[m][q]) if v else np.nan
            rows.append({"query_id": f"f{q:03d}", "method": m, "dataset": "D1", "valid": v, "scored": v,
                         "ade": e, "mid_ade": e, "chamfer": e, "hausdorff": e})
    return pd.DataFrame(rows)


def _row(table: T.ScoreTable, label: str) -> dict[str, object]:
    heads = [c.header for c in table.columns]
    (row,) = [dict(zip(heads, r, strict=True)) for r in table.rows if str(r[0]).startswith(label)]
    return row


def test_a_model_valid_only_on_the_easiest_tenth_is_not_best() -> None:
    df = _frame()
    own = {m: df.loc[(df["method"] == m) & df["valid"], "ade"].mean() for m in MODELS if m != "none_det"}
    assert min(own, key=lambda m: own[m]) == "easy_det"  # what the old rule (own valid mean) picked
    sel = select_best(df, list(MODELS))
    assert sel.select == "ade-valid" and sel.best == "b_det"
    assert sel.group == ("a_det", "b_det") and len(sel.shared) == N
    table = T.zeroshot_table(df, MODELS, n_boot=200)
    assert [r[0] for r in table.rows if str(r[0]).endswith("(best)")] == ["B (best)"]
    assert any(f"Shared valid queries: {N} of {N}" in n for n in table.notes)
    assert _row(table, "Easy-only")["ADE on shared (px)"] is None  # not valid on all shared queries
    # --select ade: the shared queries are the easy ones, where the easy-only model is best
    sel_ade = select_best(df, list(MODELS), select="ade")
    assert sel_ade.best == "easy_det" and len(sel_ade.shared) == N_EASY
    assert sel_ade.group == ("easy_det", "a_det", "b_det")  # the never-valid model does not empty the set
    t_ade = T.zeroshot_table(df, MODELS, select="ade", n_boot=200)
    assert any(f"Shared valid queries: {N_EASY} of {N}" in n for n in t_ade.notes)
    assert any("--select ade:" in n for n in t_ade.notes)


def test_p_columns_name_their_side_and_holm_is_never_below_its_raw_p() -> None:
    df = _frame(seed=3)
    for select in ("ade-valid", "ade"):
        table = T.zeroshot_table(df, MODELS, select=select, n_boot=200)
        heads = [c.header for c in table.columns]
        assert [h for h in heads if h.startswith("p ")] == ["p vs best (two-sided)", "p Holm (two-sided)"]
        i, j = heads.index("p vs best (two-sided)"), heads.index("p Holm (two-sided)")
        pairs = [(r[i], r[j]) for r in table.rows if r[i] is not None]
        assert len(pairs) == 2  # the two other models with valid answers; none for the never-valid one
        for raw, adj in pairs:
            assert isinstance(raw, float) and isinstance(adj, float)
            assert 0.0 <= raw <= adj <= 1.0
        assert all(r[i] is None and r[j] is None for r in table.rows
                   if str(r[0]).endswith("(best)") or str(r[0]).startswith("Never"))


def test_no_valid_answer_no_best_and_unknown_select_refused() -> None:
    df = _frame()
    none = df[df["method"] == "none_det"]
    sel = select_best(none, ["none_det"])
    assert sel.best is None and sel.shared == ()
    table = T.zeroshot_table(none, {"none_det": "Never valid"}, n_boot=100)
    assert not any(str(r[0]).endswith("(best)") for r in table.rows)
    with pytest.raises(ConfigError, match="select"):
        select_best(df, list(MODELS), select="valid")
