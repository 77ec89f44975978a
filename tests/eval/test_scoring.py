"""Joining predictions with references: validity policy, missing and bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eval.outputs import write_score_dir
from eval.scoring import PER_QUERY_COLUMNS, ScoreConfig, load_scores, read_per_query, score_files
from scenes.errors import ConfigError, DataFormatError


def test_per_query_rows_and_missing_counted_invalid(dataset: tuple[Path, Path]) -> None:
    refs, preds = dataset
    run = score_files([preds], refs)
    df = run.per_query
    assert tuple(df.columns) == PER_QUERY_COLUMNS
    assert len(df) == 3 * 24  # every method has a row for every reference query
    bad = df[df.method == "bad"]
    assert (bad.status == "missing").sum() == 2 and (bad.status == "invalid").sum() == 2
    assert bad.valid.sum() == 20 and bad.scored.sum() == 20
    assert any("bad: 2 of 24 reference queries have no prediction" in n for n in run.notes)
    assert df.loc[df.method == "good", "ade"].mean() < bad["ade"].mean()
    udav = df[df.method == "udav"]
    assert (udav.n_samples == 5).all() and udav.dispersion_px.notna().all()
    assert run.producers["good"] == ["aaa"]


def test_straight_substitution(dataset: tuple[Path, Path]) -> None:
    refs, preds = dataset
    run = score_files([preds], refs, ScoreConfig(invalid="straight"))
    bad = run.per_query[run.per_query.method == "bad"]
    assert bad.scored.all() and bad.substituted.sum() == 4 and bad.valid.sum() == 20
    assert np.isfinite(bad.ade).all()
    assert any("straight start-target segment" in n for n in run.notes)


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def test_prediction_for_unknown_query_names_file_and_line(dataset: tuple[Path, Path], tmp_path: Path) -> None:
    refs, preds = dataset
    lines = preds.read_text().splitlines()
    obj = json.loads(lines[2])
    obj["query_id"] = "D9/zzz/1"
    lines[2] = json.dumps(obj)
    bad = _write(tmp_path / "p.jsonl", lines)
    with pytest.raises(DataFormatError, match=r"p\.jsonl:3: .*D9/zzz/1.*no pathguide reference"):
        score_files([bad], refs)


def test_duplicate_across_files_and_malformed_and_nan(dataset: tuple[Path, Path], tmp_path: Path) -> None:
    refs, preds = dataset
    first = preds.read_text().splitlines()[0]
    other = _write(tmp_path / "again.jsonl", ["", first])
    with pytest.raises(DataFormatError, match=r"again\.jsonl:2: .*already given at .*preds_pathguide\.jsonl:1"):
        score_files([preds, other], refs)
    broken = _write(tmp_path / "broken.jsonl", [first, '{"query_id": "D1/f000/1", '])
    with pytest.raises(DataFormatError, match=r"broken\.jsonl:2: malformed JSON"):
        score_files([broken], refs)
    obj = json.loads(first)
    obj["waypoints"][1][0] = float("nan")
    nan = _write(tmp_path / "nan.jsonl", [json.dumps(obj)])
    with pytest.raises(DataFormatError, match=r"nan\.jsonl:1: .*not finite"):
        score_files([nan], refs)


def test_config_and_kind_errors(dataset: tuple[Path, Path]) -> None:
    refs, preds = dataset
    with pytest.raises(ConfigError, match="invalid policy"):
        ScoreConfig(invalid="drop")
    with pytest.raises(DataFormatError, match="no references of kind 'executed'"):
        score_files([preds], refs, ScoreConfig(kind="executed"))


def test_score_dir_roundtrip(dataset: tuple[Path, Path], tmp_path: Path) -> None:
    refs, preds = dataset
    run = score_files([preds], refs, ScoreConfig(m=12))
    paths = write_score_dir(run, tmp_path / "out", {"config": {"udav": {"tau": 0.6}}, "config_hash": "x"})
    assert all(p.is_file() for p in paths.values())
    df = read_per_query(tmp_path / "out" / "per_query.csv")
    assert df["valid"].dtype == bool and len(df) == len(run.per_query)
    np.testing.assert_allclose(df["ade"], run.per_query["ade"], rtol=1e-5)
    both, manifests = load_scores([tmp_path / "out"])
    assert manifests[0]["score_config"]["m"] == 12
    with pytest.raises(DataFormatError, match="more than one score folder"):
        load_scores([tmp_path / "out", tmp_path / "out"])


def test_a_folder_for_references_or_predictions_says_folder(dataset: tuple[Path, Path],
                                                            tmp_path: Path) -> None:
    from scenes.records import read_predictions, read_references

    refs, preds = dataset
    run = tmp_path / "run"
    (run / "split").mkdir(parents=True)
    (run / "split" / "references_pathguide.jsonl").write_text(refs.read_text())
    with pytest.raises(DataFormatError) as err:
        score_files([preds], run)
    msg = str(err.value)
    assert msg.startswith(f"{run}: is a folder; expected a references JSONL file.")
    assert "not found" not in msg and "\n" not in msg
    assert f"Fix: pass the file itself, e.g. {run / 'split' / 'references_pathguide.jsonl'}" in msg
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataFormatError, match=r"is a folder.*<run>/split/references_pathguide\.jsonl "
                                              r"or <run>/tracks/references_executed\.jsonl"):
        read_references(empty)
    with pytest.raises(DataFormatError, match=r"is a folder; expected a predictions JSONL file.*"
                                              + str(preds.name)):
        score_files([preds.parent], refs)
    with pytest.raises(DataFormatError, match=r"is a folder; expected a predictions JSONL file"):
        read_predictions(empty)
