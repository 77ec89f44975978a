"""Issue 29 (items 6, 7): partial or empty results never replace good ones.

`udav score` and `udav tables` write into a hidden sibling folder and move the files in only
once all are written; an empty table needs --force to replace a good one.
"""

from __future__ import annotations

import errno
import re
from pathlib import Path

import pytest

from pipeline.cli import main

_CLOCK = re.compile(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(?:\+00:00)?")


def _snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` (folders as None) with its bytes, the manifest's creation time
    (written into the manifest and the tables' notes) masked: a rerun a second later is the
    same result."""
    return {str(p.relative_to(root)): (_CLOCK.sub(b"<time>", p.read_bytes()) if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def _temps(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".tmp" in p.name)


def _score(preds: Path, refs: Path, out: Path, *extra: str) -> int:
    return main(["score", "--predictions", str(preds), "--references", str(refs), "--out", str(out), *extra])


@pytest.mark.parametrize("exc", [KeyboardInterrupt(), OSError(errno.ENOSPC, "No space left on device", "x")],
                         ids=["interrupt", "disk-full"])
def test_score_killed_after_per_query_leaves_old_folder(dataset: tuple[Path, Path], tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch,
                                                        exc: BaseException) -> None:
    import eval.outputs as outputs

    refs, preds = dataset
    out = tmp_path / "runs" / "scores"
    assert _score(preds, refs, out, "--m", "16") == 0
    before = _snapshot(out)
    assert "per_query.csv" in before and "summary.md" in before

    def boom(*args: object, **kwargs: object) -> None:
        raise exc

    monkeypatch.setattr(outputs, "summary_table", boom)  # after per_query.csv and manifest.json
    assert _score(preds, refs, out, "--m", "8") in (1, 130)  # different numbers, had it finished
    assert _snapshot(out) == before
    assert _temps(out.parent) == []


def test_stale_temporary_folder_is_removed_and_rerun_is_identical(dataset: tuple[Path, Path],
                                                                  tmp_path: Path) -> None:
    refs, preds = dataset
    out = tmp_path / "scores"
    assert _score(preds, refs, out) == 0
    first = _snapshot(out)
    stale = tmp_path / ".scores.tmp-99999"  # a run killed with -9 mid-write
    stale.mkdir()
    (stale / "per_query.csv").write_text("query_id\n")
    (out / "notes.txt").write_text("mine")  # a file the command does not own stays
    assert _score(preds, refs, out) == 0
    assert _temps(tmp_path) == []
    after = _snapshot(out)
    assert after.pop("notes.txt") == b"mine"
    assert after == first

    tabs = tmp_path / "tables"
    assert main(["tables", "--scores", str(out), "--table", "summary", "--out", str(tabs)]) == 0
    t1 = _snapshot(tabs)
    assert main(["tables", "--scores", str(out), "--table", "summary", "--out", str(tabs)]) == 0
    assert _snapshot(tabs) == t1 and _temps(tmp_path) == []


def test_empty_table_does_not_replace_good_one_without_force(dataset: tuple[Path, Path], tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    refs, preds = dataset
    good, empty = tmp_path / "good", tmp_path / "empty"
    assert _score(preds, refs, good) == 0
    empty.mkdir()
    header = (good / "per_query.csv").read_text().splitlines()[0]
    (empty / "per_query.csv").write_text(header + "\n")
    tabs = tmp_path / "tables"
    assert main(["tables", "--scores", str(good), "--table", "summary", "--out", str(tabs)]) == 0
    (tabs / "other.md").write_text("another table")
    before = _snapshot(tabs)
    capsys.readouterr()

    assert main(["tables", "--scores", str(empty), "--table", "summary", "--out", str(tabs)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "per_query.csv" in err and "--force" in err
    assert _snapshot(tabs) == before and _temps(tmp_path) == []

    assert main(["tables", "--scores", str(empty), "--table", "summary", "--out", str(tabs),
                 "--force"]) == 0
    after = _snapshot(tabs)
    assert after["summary.md"] != before["summary.md"] and after["other.md"] == b"another table"
    assert _temps(tmp_path) == []
