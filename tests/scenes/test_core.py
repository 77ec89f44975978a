"""Core data model: Trajectory, config loading, records, CLI basics."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.cli import main
from scenes import ClassMap, DataFormatError, Trajectory
from scenes.config import from_dict, load_config
from scenes.errors import ConfigError
from scenes.records import PredictionRecord, read_predictions, read_references, write_predictions


def test_trajectory_is_immutable_and_validated() -> None:
    t = Trajectory(np.array([[0.0, 0.0], [3.0, 4.0]]), "f1", "test")
    assert t.length_px == pytest.approx(5.0)
    with pytest.raises(ValueError):
        t.xy_px[0, 0] = 1.0
    with pytest.raises(DataFormatError, match="not finite"):
        Trajectory(np.array([[0.0, 0.0], [np.nan, 1.0]]))
    with pytest.raises(DataFormatError, match="at least 2"):
        Trajectory(np.array([[0.0, 0.0]]))


def test_resample_keeps_endpoints_and_spacing() -> None:
    t = Trajectory(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    r = t.resampled(5)
    np.testing.assert_allclose(r.xy_px, [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]])
    assert r.length_px == pytest.approx(t.length_px)


points = st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)), min_size=2, max_size=30)


@settings(max_examples=60, deadline=None)
@given(points, st.integers(2, 40))
def test_resample_invariants(pts: list[tuple[float, float]], m: int) -> None:
    t = Trajectory(np.array(pts))
    r = t.resampled(m)
    assert len(r) == m
    np.testing.assert_array_equal(r.start, t.start)
    np.testing.assert_array_equal(r.end, t.end)
    # resampling never lengthens a path; spacing is uniform
    assert r.length_px <= t.length_px * (1 + 1e-9) + 1e-6
    if t.length_px > 1e-6:
        seg = np.hypot(*np.diff(r.xy_px, axis=0).T)
        assert np.all(seg <= t.length_px / (m - 1) + 1e-6)


@dataclasses.dataclass(frozen=True)
class _Inner:
    k: int = 5
    tau: float = 0.1


@dataclasses.dataclass(frozen=True)
class _Cfg:
    name: str
    inner: _Inner = dataclasses.field(default_factory=_Inner)
    taus: tuple[float, ...] = (0.1,)


def test_config_typo_names_key_and_suggests(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("name: x\ninner:\n  kk: 3\n")
    with pytest.raises(ConfigError, match=r"inner\.kk.*did you mean 'inner\.k'"):
        load_config(_Cfg, p)
    cfg = from_dict(_Cfg, {"name": "y", "inner": {"k": 2}, "taus": [0.05, 0.2]})
    assert cfg.inner.k == 2 and cfg.taus == (0.05, 0.2)
    with pytest.raises(ConfigError, match="expected an integer"):
        from_dict(_Cfg, {"name": "y", "inner": {"k": "two"}})
    with pytest.raises(ConfigError, match="required key missing"):
        from_dict(_Cfg, {})


def test_prediction_round_trip_and_errors(tmp_path: Path) -> None:
    recs = [
        PredictionRecord("D1/f1/1", "astar", "ok", None, np.array([[0.0, 0], [1, 1]]), u_max=0.2,
                         producer={"hash": "abc"}),
        PredictionRecord("D1/f1/2", "astar", "unreachable", "goal enclosed by water", None),
    ]
    p = write_predictions(tmp_path / "p.jsonl", recs)
    back = read_predictions(p)
    assert [r.status for r in back] == ["ok", "unreachable"]
    np.testing.assert_array_equal(back[0].waypoints, recs[0].waypoints)
    assert back[0].u_max == 0.2 and back[0].producer == {"hash": "abc"}
    lines = p.read_text().splitlines()
    (tmp_path / "dup.jsonl").write_text(lines[0] + "\n" + lines[0] + "\n")
    with pytest.raises(DataFormatError, match=r"dup\.jsonl:2: .*already given on line 1"):
        read_predictions(tmp_path / "dup.jsonl")
    (tmp_path / "bad.jsonl").write_text(lines[0] + "\n{not json\n")
    with pytest.raises(DataFormatError, match=r"bad\.jsonl:2: malformed JSON"):
        read_predictions(tmp_path / "bad.jsonl")
    obj = json.loads(lines[0])
    obj["waypoints"][1] = [float("nan"), 1.0]
    (tmp_path / "nan.jsonl").write_text(json.dumps(obj) + "\n")
    with pytest.raises(DataFormatError, match=r"nan\.jsonl:1: 'waypoints' point 1 is not finite"):
        read_predictions(tmp_path / "nan.jsonl")


def test_reference_kind_validated(tmp_path: Path) -> None:
    p = tmp_path / "r.jsonl"
    p.write_text(json.dumps({"query_id": "D1/f/1", "flight": "D1", "frame_id": "f", "kind": "gps",
                             "waypoints": [[0, 0], [1, 1]]}) + "\n")
    with pytest.raises(DataFormatError, match="kind 'gps'"):
        read_references(p)


def test_classmap_paper_and_file(tmp_path: Path) -> None:
    cm = ClassMap.paper()
    assert len(cm) == 9 and cm.names[0] == "background" and cm.id_of("tree") == 8
    f = tmp_path / "labels.txt"
    f.write_text("__ignore__\nground\nrock\n")
    assert ClassMap.from_file(f).names == ("ground", "rock")


def test_cli_version_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert "udav-toolkit" in capsys.readouterr().out
    assert main([]) == 0


def test_infinite_u_max_round_trips(tmp_path: Path) -> None:
    rec = PredictionRecord("D1/f1/1", "udav", "ok", None, np.array([[0.0, 0], [1, 1]]), u_max=float("inf"))
    back = read_predictions(write_predictions(tmp_path / "p.jsonl", [rec]))
    assert back[0].u_max == float("inf")
