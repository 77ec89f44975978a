"""`udav costmap` and `udav plan astar` on the synthetic sample flight: records, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.cli import main
from scenes.flight import read_flight
from scenes.records import read_predictions


def test_costmap_then_plan_astar_resumable(sample_flight: Path, tmp_path: Path, capsys):
    maps = tmp_path / "cm"
    assert main(["costmap", "--flight", str(sample_flight), "--out", str(maps),
                 "--format", "tif", "png"]) == 0
    fd = read_flight(sample_flight)
    assert sorted(p.stem for p in maps.glob("*.npy")) == sorted(fd.labels)
    out = tmp_path / "astar.jsonl"
    assert main(["plan", "astar", "--flight", str(sample_flight), "--costmaps", str(maps),
                 "--out", str(out)]) == 0
    recs = read_predictions(out)
    queries = fd.queries()
    assert [r.query_id for r in recs] == [q.query_id for q in queries]
    for r, q in zip(recs, queries, strict=True):
        assert r.method == "astar" and r.producer["hash"] and r.latency_s is not None
        if r.ok:
            assert r.waypoints.shape == (16, 2)
            assert np.linalg.norm(r.waypoints[0] - q.start_xy) <= 5.0 + 1
            assert r.extra["cost"] > 0
        else:
            assert r.reason
    capsys.readouterr()
    assert main(["plan", "astar", "--flight", str(sample_flight), "--costmaps", str(maps),
                 "--out", str(out)]) == 0
    assert f"0 planned, {len(queries)} up to date" in capsys.readouterr().out
    assert [r.to_json() for r in read_predictions(out)] == [r.to_json() for r in recs]
    # Other settings -> another producer hash -> everything is replanned, nothing duplicated.
    assert main(["plan", "astar", "--flight", str(sample_flight), "--costmaps", str(maps),
                 "--out", str(out), "--connectivity", "4"]) == 0
    assert f"{len(queries)} planned, 0 up to date" in capsys.readouterr().out
    again = read_predictions(out)
    assert len(again) == len(queries)
    assert all(a.producer["hash"] != b.producer["hash"] for a, b in zip(again, recs, strict=True))


def test_plan_astar_missing_costmap_is_failed_record(sample_flight: Path, tmp_path: Path):
    empty = tmp_path / "none"
    empty.mkdir()
    out = tmp_path / "p.jsonl"
    assert main(["plan", "astar", "--flight", str(sample_flight), "--costmaps", str(empty),
                 "--out", str(out)]) == 0
    recs = read_predictions(out)
    assert recs and all(r.status == "failed" and "no cost map" in r.reason for r in recs)


def test_plan_astar_bad_folder_exits_1(sample_flight: Path, tmp_path: Path, capsys):
    assert main(["plan", "astar", "--flight", str(sample_flight), "--costmaps",
                 str(tmp_path / "absent"), "--out", str(tmp_path / "p.jsonl")]) == 1
    assert "cost map folder not found" in capsys.readouterr().err
