"""`udav score`, `udav tables`, `udav figures` end to end through pipeline.cli.main."""

from __future__ import annotations

from pathlib import Path

import pytest

from eval.scoring import read_per_query
from pipeline.cli import main
from scenes.io import write_json


def test_score_tables_figures_end_to_end(dataset: tuple[Path, Path], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    refs, preds = dataset
    run_manifest = write_json(tmp_path / "run_manifest.json",
                              {"config": {"udav": {"tau": 0.55}}, "config_hash": "abc", "seeds": {"k": 1}})
    out = tmp_path / "scores"
    assert main(["score", "--predictions", str(preds), "--references", str(refs), "--out", str(out),
                 "--m", "16", "--run-manifest", str(run_manifest)]) == 0
    for name in ("per_query.csv", "summary.csv", "summary.md", "summary.tex", "summary.json", "manifest.json"):
        assert (out / name).is_file()
    df = read_per_query(out / "per_query.csv")
    assert {"query_id", "method", "dataset", "valid", "ade", "mid_ade", "chamfer", "hausdorff", "fde"} <= set(df)
    assert "config hash abc" in (out / "summary.md").read_text()
    assert "bad: 2 of 24" in capsys.readouterr().out

    tabs = tmp_path / "tables"
    assert main(["tables", "--scores", str(out), "--table", "planner", "--out", str(tabs),
                 "--method", "good=K=5 medoid", "--method", "udav=UDAV", "--tau", "udav=0.55",
                 "--sweep-nominal", "udav", "--sweep-reconsidered", "good", "--sweep-taus", "0.3,0.6"]) == 0
    md = (tabs / "planner_comparison.md").read_text()
    assert "K=5 medoid" in md and "UDAV, τ=0.60" in md and "Producing run: Run: config hash abc" in md
    assert main(["tables", "--scores", str(out), "--table", "latency", "--out", str(tabs),
                 "--k", "udav=5"]) == 0

    png = tmp_path / "u.png"
    assert main(["figures", "--scores", str(out), "--figure", "umax", "--method", "udav",
                 "--out", str(png)]) == 0
    assert png.is_file() and "τ = 0.55" in capsys.readouterr().out  # tau read from the run config
    assert main(["figures", "--figure", "paths", "--predictions", str(preds), "--references", str(refs),
                 "--query", "D1/f003/1", "--samples-of", "udav", "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").stat().st_size > 5000


def test_cli_user_errors_exit_1(dataset: tuple[Path, Path], tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    refs, preds = dataset
    bad = tmp_path / "bad.jsonl"
    bad.write_text(preds.read_text().splitlines()[0] + "\nnot json\n")
    assert main(["score", "--predictions", str(bad), "--references", str(refs), "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "bad.jsonl:2" in err and err.count("\n") == 1
    assert main(["tables", "--scores", str(tmp_path / "nowhere"), "--table", "summary",
                 "--out", str(tmp_path)]) == 1
    assert "per_query.csv not found" in capsys.readouterr().err


def test_tables_and_figures_read_rows_labels_and_taus_from_method_names(dataset: tuple[Path, Path],
                                                                         tmp_path: Path) -> None:
    """Without --method, the planner table lists every scored method in the paper's order with
    its label, takes each UDAV method's tau from its name, and --sweep-family finds the sweep."""
    import json

    refs, preds = dataset
    rename = {"good": "astar_medoid_k5", "bad": "astar", "udav": "astar_udav_tau0.30"}
    lines = []
    for ln in preds.read_text().splitlines():
        rec = json.loads(ln)
        rec["method"] = rename[rec["method"]]
        lines.append(json.dumps(rec))
        if rec["method"] == "astar_udav_tau0.30":
            lines.append(json.dumps({**rec, "method": "astar_udav_tau0.60"}))
    named = tmp_path / "named.jsonl"
    named.write_text("\n".join(lines) + "\n")
    out = tmp_path / "scores"
    assert main(["score", "--predictions", str(named), "--references", str(refs), "--out", str(out)]) == 0
    tabs = tmp_path / "tables"
    assert main(["tables", "--scores", str(out), "--table", "planner", "--out", str(tabs),
                 "--sweep-family", "astar"]) == 0
    md = (tabs / "planner_comparison.md").read_text()
    rows = [ln.split("|")[1].strip() for ln in md.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert rows[1:5] == ["SegFormer + A*", "Classical medoid (K=5)", "Classical UDAV (τ=0.3)",
                         "Classical UDAV (τ=0.6)"]
    assert "UDAV, τ=0.30" in md and "UDAV, τ=0.60" in md  # the sweep rows
    png = tmp_path / "sweep.png"
    assert main(["figures", "--scores", str(out), "--figure", "sweep", "--family", "astar",
                 "--out", str(png)]) == 0
    assert png.stat().st_size > 5000
    assert main(["figures", "--scores", str(out), "--figure", "sweep", "--family", "qwen",
                 "--out", str(png)]) == 1  # no qwen methods: one clear line, exit 1
