"""Tables: every format renders with its notes; the paper's builders on hand data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from eval import tables as T
from eval.outputs import score_manifest
from eval.scoring import ScoreConfig, score_files
from scenes.errors import DataFormatError
from tests.eval.conftest import make_dataset


@pytest.fixture()
def scored(dataset: tuple[Path, Path]) -> tuple[pd.DataFrame, T.TableContext]:
    refs, preds = dataset
    run = score_files([preds], refs)
    manifest = score_manifest(run, {"config_hash": "runhash", "seeds": {"sampling": 3},
                                    "model_ids": {"qwen": "local/qwen2.5-vl"}})
    return run.per_query, T.context_from_manifests([manifest])


def test_table_renders_all_formats_with_notes(tmp_path: Path) -> None:
    table = T.ScoreTable("t", "A title", (T.Column("Method", ""), T.Column("ADE", "{:.1f}", "min"),
                                          T.Column("Range", "{:.1f}")),
                         (("a_b", 1.25, T.MeanStd(2.0, 0.5)), ("c", None, T.MeanStd(3.0, np.nan))),
                         frozenset({(0, 1)}), (1,), ("M = 16.", "50% valid"))
    paths = table.write(tmp_path)
    assert sorted(p.suffix for p in paths) == [".csv", ".json", ".md", ".tex"]
    md, tex, csv_text = table.to_markdown(), table.to_latex(), table.to_csv()
    assert "| a_b | **1.2** | 2.0 ± 0.5 |" in md and "- M = 16." in md
    assert r"a\_b & \textbf{1.2} & $2.0 \pm 0.5$ \\" in tex and r"50\% valid" in tex
    assert tex.count(r"\midrule") == 2 and r"\toprule" in tex and r"\bottomrule" in tex
    assert csv_text.splitlines()[0] == "Method,ADE,Range mean,Range std"
    assert "# M = 16." in csv_text
    js = json.loads(table.to_json())
    assert js["rows"][0]["Range"] == {"mean": 2.0, "std": 0.5} and js["notes"][0] == "M = 16."


def test_summary_and_notes_carry_manifest(scored) -> None:
    df, ctx = scored
    t = T.summary_table(df, ctx)
    text = "\n".join(t.notes)
    assert "M = 16" in text and "Validity:" in text and "n = 24 queries per method" in text
    assert "config hash runhash" in text and "sampling=3" in text and "local/qwen2.5-vl" in text
    assert "bad: 2 of 24 reference queries have no prediction" in text
    assert len(t.rows) == 3 * 3  # methods x (D1, D2, Combined)


def test_finetuning_table_bold_best_per_dataset(scored) -> None:
    df, ctx = scored
    t = T.finetuning_table(df, {"bad": "Qwen (zero-shot)", "good": "Qwen after D1 fine-tuning"}, ctx)
    assert [r[0] for r in t.rows] == ["D1", "D1", "D2", "D2", "Combined", "Combined"]
    assert t.breaks == (0, 2, 4)
    # 'good' has lower errors and 100% valid in every dataset: its cells are bold
    for i in (1, 3, 5):
        assert {(i, j) for j in range(2, 7)} <= t.bold
    assert (0, 2) not in t.bold
    exp = df[(df.method == "good") & (df.dataset == "D1") & df.scored].ade.mean()
    assert t.rows[1][2] == pytest.approx(exp)
    with pytest.raises(DataFormatError, match="not in the scores"):
        T.finetuning_table(df, {"nope": "x"}, ctx)


def test_latency_table(scored) -> None:
    df, ctx = scored
    df = pd.concat([df, df[df.method == "udav"].assign(method="udav10", latency_s=lambda d: d.latency_s * 1.5)])
    t = T.latency_table(df, {"udav10": 10, "udav": 5}, ctx, highlight_k=5)
    assert [r[0] for r in t.rows] == [5, 10]
    assert t.rows[1][4] == pytest.approx(1.5) and t.rows[0][4] == pytest.approx(1.0)
    assert t.rows[0][3] == pytest.approx(t.rows[0][1] / 5)
    assert (0, 0) in t.bold and "1.50×" in t.to_markdown()


def _hand_scores() -> pd.DataFrame:
    """Four queries of one dataset: 'det' and 'med' always valid, 'udav' invalid on q3; the
    medoid's u_max (the UDAV record carries the same) is 0.2, 0.5, 0.7, 0.9."""
    ade = {"det": [1.0, 2.0, 3.0, 4.0], "med": [2.0, 2.0, 2.0, 10.0], "udav": [1.0, 1.5, 5.0, np.nan]}
    rows = []
    for m, vals in ade.items():
        for i, v in enumerate(vals):
            ok = bool(np.isfinite(v))
            rows.append({"query_id": f"D1/f{i:03d}/1", "method": m, "dataset": "D1", "valid": ok, "scored": ok,
                         "ade": v, "u_max": [0.2, 0.5, 0.7, 0.9][i] if m != "det" else np.nan})
    return pd.DataFrame(rows)


def test_planner_table_with_sweep_and_reconsideration() -> None:
    """Every cell worked out by hand: Valid %, mean, median, P90, P95 (numpy's linear
    percentiles), the UDAV run's reconsideration % at its tau, the sweep rows of Eq.
    selective_replanning below a rule, and bold exactly on each error column's minimum."""
    from eval.stats import threshold_sweep

    df = _hand_scores()
    sweep = threshold_sweep(df, "med", "udav", [0.3, 0.8])
    t = T.planner_table(df, {"det": "Deterministic", "med": "K=5 medoid", "udav": "UDAV"}, T.TableContext(),
                        taus={"udav": 0.6}, sweep=sweep)
    expect = [
        ("Deterministic", 100.0, 2.5, 2.5, 3.7, 3.85, None),
        ("K=5 medoid", 100.0, 4.0, 2.0, 7.6, 8.8, None),
        ("UDAV", 75.0, 2.5, 1.5, 4.3, 4.65, 50.0),              # scored 1, 1.5, 5; u 0.7, 0.9 > 0.6
        # tau 0.3: q1..q3 take udav's (1.5, 5, invalid), q0 the medoid's 2
        ("UDAV, τ=0.30", 75.0, 8.5 / 3, 2.0, 4.4, 4.7, 75.0),
        # tau 0.8: only q3 takes udav's (invalid); 2, 2, 2 from the medoid
        ("UDAV, τ=0.80", 75.0, 2.0, 2.0, 2.0, 2.0, 25.0),
    ]
    assert len(t.rows) == len(expect)
    for got, want in zip(t.rows, expect, strict=True):
        assert got[0] == want[0]
        assert got[6] == (None if want[6] is None else pytest.approx(want[6]))
        assert list(got[1:6]) == pytest.approx(list(want[1:6])), want[0]
    assert t.breaks == (2, 3)  # a rule above the UDAV run and above the sweep
    # best per error column over all rows; Valid and Reconsider. are never bold
    assert t.bold == {(4, 2), (2, 3), (4, 4), (4, 5)}
    md = t.to_markdown()
    assert "| UDAV | 75.0% | 2.50 | **1.50** | 4.30 | 4.65 | 50.0% |" in md
    assert "| UDAV, τ=0.80 | 75.0% | **2.00** | 2.00 | **2.00** | **2.00** | 25.0% |" in md
    assert r"$\tau$" in t.to_latex() and "tau per method: UDAV 0.6." in t.notes


def test_physical_table_needs_executed_and_gives_mean_std(tmp_path: Path, scored) -> None:
    df, ctx = scored
    with pytest.raises(DataFormatError, match="executed"):
        T.physical_table(df, {"good": "Human"}, ctx)
    refs, preds = make_dataset(tmp_path, kind="executed")
    ex = score_files([preds], refs, ScoreConfig(kind="executed")).per_query
    t = T.physical_table(ex, {"good": "Human", "bad": "Qwen"}, ctx, pathguide=1)
    cell = t.rows[0][2]
    assert isinstance(cell, T.MeanStd)
    vals = ex[(ex.method == "good") & (ex.dataset == "D1") & ex.scored].ade
    assert cell.mean == pytest.approx(vals.mean()) and cell.std == pytest.approx(vals.std(ddof=1))
    assert "±" in t.to_markdown() and r"\pm" in t.to_latex()


def test_crop_ablation_on_triggered_subset(scored) -> None:
    df, ctx = scored
    t = T.crop_ablation_table(df, "bad", {"good": "Peak crop", "udav": "Broad crop"}, ctx,
                              nominal="udav", tau=0.5, n_boot=500, seed=1)
    trig = T.triggered_queries(df, "udav", 0.5)
    assert 0 < len(trig) < 24 and f"Subset: {len(trig)} queries" in "\n".join(t.notes)
    assert t.rows[0][0] == "No additional crop" and t.rows[1][0] == "Peak crop"
    assert t.rows[1][9] >= t.rows[1][8]  # Holm never lowers a p-value
    with pytest.raises(DataFormatError, match="triggered subset"):
        T.crop_ablation_table(df, "bad", {"good": "x"}, ctx)
