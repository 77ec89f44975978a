"""Flight layout and PathGuide files: round trips, bad inputs (one clear error each), adapters."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ingest.writer import write_flight
from scenes.errors import DataFormatError, MissingFileError, ToolkitError
from scenes.flight import (
    FlightData,
    available_adapters,
    read_flight,
    read_frames_csv,
    read_ugv_csv,
    register_adapter,
)
from scenes.frames import Frame
from scenes.images import write_rgb
from scenes.pathguides import PathGuide, read_pathguides, write_pathguides
from scenes.records import read_references, write_references


def _guide(fid: str, index: int, pts: list[list[float]]) -> PathGuide:
    return PathGuide.from_points(fid, index, np.array(pts, dtype=np.float64))


@pytest.fixture()
def small_flight(tmp_path: Path) -> Path:
    """A hand-made 3-frame flight with GPS columns, 2 PathGuides, a UGV track and one label."""
    src = tmp_path / "src"
    frames = []
    for i in range(3):
        img = np.full((20, 30, 3), 40 * i, dtype=np.uint8)
        path = src / f"img{i}.png"
        write_rgb(path, img)
        frames.append(Frame(f"k{i}", path, 0.5 * i, lat=47.0 + i * 1e-5, lon=8.0, alt_m=30.0,
                            heading_deg=None if i == 1 else 90.0))
    guides = [_guide("k0", 1, [[1, 2], [5, 6], [9, 10]]), _guide("k0", 3, [[1, 2], [20, 3]]),
              _guide("k2", 1, [[0.5, 0.25], [28.0, 19.0]])]
    root = tmp_path / "flight"
    write_flight(root, "D1", frames, gsd_m=0.03, camera={"width": 30, "height": 20},
                 pathguides=guides, ugv_xy={"k0": [1.0, 2.0], "k2": (0.5, 0.25)},
                 ugv_source="manual")
    (root / "labels").mkdir()
    (root / "labels" / "k0.json").write_text("{}", encoding="utf-8")
    return root


def test_write_read_round_trip(small_flight: Path) -> None:
    fd = read_flight(small_flight)
    assert isinstance(fd, FlightData)
    assert fd.name == "D1" and fd.gsd_m == pytest.approx(0.03)
    assert fd.frame_ids == ["k0", "k1", "k2"]
    f1 = fd.sequence.frame("k1")
    assert f1.timestamp_s == 0.5 and f1.lat == pytest.approx(47.00001) and f1.heading_deg is None
    assert (f1.width, f1.height) == (30, 20)
    assert f1.load_rgb()[0, 0].tolist() == [40, 40, 40]
    assert [g.index for g in fd.pathguides["k0"]] == [1, 3]
    np.testing.assert_array_equal(fd.pathguides["k0"][0].waypoints.xy_px, [[1, 2], [5, 6], [9, 10]])
    np.testing.assert_array_equal(fd.ugv_xy["k2"], [0.5, 0.25])
    assert fd.ugv_source["k0"] == "manual"
    assert fd.label_path("k0") == small_flight / "labels" / "k0.json"
    assert fd.label_path("k1") is None
    assert fd.annotated_frames == ["k0", "k2"]
    # writing what was read reproduces the same flight
    again = write_flight(small_flight.parent / "again", fd.name, fd.sequence.frames, gsd_m=fd.gsd_m,
                         camera=fd.meta["camera"], pathguides=fd.pathguides, ugv_xy=fd.ugv_xy,
                         ugv_source=fd.ugv_source)
    fd2 = read_flight(again)
    assert fd2.frame_ids == fd.frame_ids
    assert fd2.sequence.frames[1].lat == fd.sequence.frames[1].lat
    assert fd2.pathguides == fd.pathguides
    assert {k: v.tolist() for k, v in fd2.ugv_xy.items()} == {k: v.tolist() for k, v in fd.ugv_xy.items()}


def test_queries_and_references(small_flight: Path, tmp_path: Path) -> None:
    fd = read_flight(small_flight)
    qs = fd.queries({"k0": "test"})
    assert [q.query_id for q in qs] == ["D1/k0/1", "D1/k0/3", "D1/k2/1"]
    assert [q.split for q in qs] == ["test", "test", "unassigned"]
    assert qs[0].reference is not None and qs[0].reference.source == "pathguide"
    np.testing.assert_array_equal(qs[1].target_xy, [20, 3])
    assert qs[0].image_path == fd.sequence.frame("k0").path
    with pytest.raises(DataFormatError, match="split 'holdout'"):
        fd.queries({"k0": "holdout"})
    refs = fd.references()
    assert {r.kind for r in refs} == {"pathguide"}
    path = write_references(tmp_path / "refs.jsonl", refs)
    back = read_references(path)
    assert [r.query_id for r in back] == [q.query_id for q in qs]
    np.testing.assert_array_equal(back[0].waypoints, qs[0].reference.xy_px)


def test_pathguides_keep_extra_keys(tmp_path: Path) -> None:
    path = tmp_path / "pg.json"
    path.write_text(json.dumps({"frames": {"a": [
        {"index": 2, "start": [0, 0], "target": [3, 4], "waypoints": [[0, 0], [3, 4]],
         "annotator": "ann1"}]}}), encoding="utf-8")
    guides = read_pathguides(path)
    assert guides["a"][0].extra == {"annotator": "ann1"}
    write_pathguides(tmp_path / "pg2.json", guides)
    assert json.loads((tmp_path / "pg2.json").read_text())["frames"]["a"][0]["annotator"] == "ann1"


coord = st.floats(-5000, 5000, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(st.dictionaries(st.text("abcdef0123456789_", min_size=1, max_size=6),
                       st.lists(st.lists(st.tuples(coord, coord), min_size=2, max_size=12),
                                min_size=1, max_size=5), max_size=4))
def test_pathguides_round_trip_property(tmp_path_factory: pytest.TempPathFactory,
                                        doc: dict[str, list[list[tuple[float, float]]]]) -> None:
    guides = {fid: [_guide(fid, i + 1, [list(p) for p in pts]) for i, pts in enumerate(paths)]
              for fid, paths in doc.items()}
    path = tmp_path_factory.mktemp("pg") / "pathguides.json"
    write_pathguides(path, guides)
    assert read_pathguides(path) == guides


# ---------------------------------------------------------------- bad inputs

def _pg_entry(**over: object) -> dict[str, object]:
    e: dict[str, object] = {"index": 1, "start": [0, 0], "target": [5, 5],
                            "waypoints": [[0, 0], [2, 3], [5, 5]]}
    e.update(over)
    return e


@pytest.mark.parametrize(("text", "match"), [
    ('{"frames": {"k0": [', "malformed JSON"),
    ('{"frame": {}}', "expected"),
    ('{"frames": {"k0": {"index": 1}}}', "frame 'k0': expected a list"),
    (json.dumps({"frames": {"k0": [_pg_entry(index=0)]}}), "frame 'k0' PathGuide index 0: index must"),
    (json.dumps({"frames": {"k0": [_pg_entry(index=6)]}}), "index 6: index must be an integer 1..5"),
    (json.dumps({"frames": {"k0": [_pg_entry(index="1")]}}), "index must be an integer"),
    (json.dumps({"frames": {"k0": [_pg_entry(), _pg_entry()]}}), "index 1: index appears twice"),
    ('{"frames": {"k0": [{"index": 2, "start": [0, 0], "target": [5, 5], '
     '"waypoints": [[0, 0], [NaN, 1], [5, 5]]}]}}', "index 2: waypoint 1 is not finite"),
    (json.dumps({"frames": {"k0": [_pg_entry(waypoints=[[0, 0]])]}}), ">= 2"),
    (json.dumps({"frames": {"k0": [_pg_entry(start=[9, 9])]}}), "'start' .* px from the first"),
    (json.dumps({"frames": {"k0": [_pg_entry(target=[1, 1])]}}), "'target' .* px from the last"),
    (json.dumps({"frames": {"k0": [{"index": 1, "start": [0, 0], "target": [5, 5]}]}}),
     "missing key 'waypoints'"),
])
def test_bad_pathguides_one_clear_error(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "pathguides.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(DataFormatError, match=match) as info:
        read_pathguides(path)
    assert str(path) in str(info.value)


def _edit(root: Path, name: str, fn) -> None:  # type: ignore[no-untyped-def]
    p = root / name
    p.write_text(fn(p.read_text(encoding="utf-8")), encoding="utf-8")


@pytest.mark.parametrize(("name", "edit", "exc", "match"), [
    ("flight.json", lambda t: t[:-3], DataFormatError, "flight.json:.*malformed JSON"),
    ("flight.json", lambda t: '{"gsd_m": 0.1}', DataFormatError, "'name' must be"),
    ("flight.json", lambda t: '{"name": "D1", "gsd_m": -1}', DataFormatError, "'gsd_m' must be"),
    ("flight.json", lambda t: '{"name": "D1", "camera": {"width": "wide"}}', DataFormatError,
     "camera.width must be a positive integer"),
    ("frames.csv", lambda t: t.replace("k1,", "k0,", 1), DataFormatError,
     r"frames.csv:3: frame_id 'k0' already on line 2"),
    ("frames.csv", lambda t: t.replace("img1.png", "nope.png"), MissingFileError,
     "image 'nope.png' named on frames.csv line 3"),
    ("frames.csv", lambda t: t.replace(",0.5,", ",half,"), DataFormatError,
     "frames.csv:3: timestamp_s 'half' is not a number"),
    ("frames.csv", lambda t: t.replace(",0.5,", ",nan,"), DataFormatError, "not finite"),
    ("frames.csv", lambda t: t.replace(",1.0,", ",0.1,"), DataFormatError, "frames.csv:4: .*earlier"),
    ("frames.csv", lambda t: t.replace("timestamp_s", "timestamp"), DataFormatError,
     "frames.csv:1: unknown column 'timestamp' \\(did you mean 'timestamp_s'\\?\\)"),
    ("frames.csv", lambda t: t.replace("img1.png", "../../src/img1.png"), DataFormatError,
     "leaves the flight folder"),
    ("frames.csv", lambda t: t.split("\n")[0] + "\n", DataFormatError, "no frames listed"),
    ("frames.csv", lambda t: t.replace("k2,img2.png,1.0", "k2,img2.png"), DataFormatError,
     "frames.csv:4: .*fields"),
    ("ugv.csv", lambda t: t.replace("k2,", "zz,"), DataFormatError, "ugv.csv:3: frame_id 'zz' is not in"),
    ("ugv.csv", lambda t: t.replace("k2,", "k0,"), DataFormatError, "ugv.csv:3: .*already on line 2"),
    ("ugv.csv", lambda t: t.replace("x_px", "x"), DataFormatError, "unknown column 'x'"),
    ("ugv.csv", lambda t: t.replace("0.25", "inf"), DataFormatError, "y_px 'inf' is not finite"),
    ("pathguides.json", lambda t: t.replace('"k2"', '"k9"'), DataFormatError,
     "frame 'k9' has PathGuides but is not in frames.csv"),
])
def test_bad_flight_one_clear_error(small_flight: Path, name: str, edit, exc: type,  # type: ignore[no-untyped-def]
                                    match: str) -> None:
    _edit(small_flight, name, edit)
    with pytest.raises(exc, match=match) as info:
        read_flight(small_flight)
    assert isinstance(info.value, ToolkitError)
    assert "\n" not in str(info.value)


def test_missing_pieces(small_flight: Path, tmp_path: Path) -> None:
    with pytest.raises(MissingFileError, match="flight folder"):
        read_flight(tmp_path / "nowhere")
    (small_flight / "labels" / "ghost.json").write_text("{}", encoding="utf-8")
    with pytest.raises(DataFormatError, match="frame 'ghost', which is not in frames.csv"):
        read_flight(small_flight)
    (small_flight / "labels" / "ghost.json").unlink()
    (small_flight / "frames.csv").unlink()
    with pytest.raises(MissingFileError, match="frames.csv not found"):
        read_flight(small_flight)


def test_optional_files_may_be_absent(small_flight: Path) -> None:
    (small_flight / "pathguides.json").unlink()
    (small_flight / "ugv.csv").unlink()
    shutil.rmtree(small_flight / "labels")
    fd = read_flight(small_flight)
    assert fd.pathguides == {} and fd.ugv_xy == {} and fd.queries() == [] and fd.labels == {}


def test_frames_csv_accepts_root_relative_paths(small_flight: Path) -> None:
    _edit(small_flight, "frames.csv", lambda t: t.replace("img0.png", "frames/img0.png"))
    frames = read_frames_csv(small_flight / "frames.csv", small_flight)
    assert frames[0].path == small_flight / "frames" / "img0.png"


def test_csv_encoding(small_flight: Path) -> None:
    p = small_flight / "frames.csv"
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())  # a spreadsheet's UTF-8 BOM is fine
    assert read_flight(small_flight).frame_ids == ["k0", "k1", "k2"]
    p.write_bytes(p.read_bytes().replace(b"k1", b"k\xff1"))
    with pytest.raises(DataFormatError, match="not UTF-8"):
        read_flight(small_flight)


def test_read_ugv_csv_without_source(tmp_path: Path) -> None:
    p = tmp_path / "ugv.csv"
    p.write_text("frame_id,x_px,y_px\na,1.5,2\n\nb,3,4\n", encoding="utf-8")
    xy, src = read_ugv_csv(p)
    assert xy["a"].tolist() == [1.5, 2.0] and src == {"a": "", "b": ""}


def test_adapter_seam(small_flight: Path, tmp_path: Path) -> None:
    """A raw layout (here: a folder holding the native flight under 'converted/') plugs in."""
    raw = tmp_path / "raw"
    shutil.copytree(small_flight, raw / "converted")

    def convert(root: Path) -> FlightData:
        return read_flight(root / "converted")

    register_adapter("test-raw", convert)
    assert "test-raw" in available_adapters()
    assert read_flight(raw, adapter="test-raw").name == "D1"
    with pytest.raises(DataFormatError, match="unknown flight adapter 'ga3t-raw'"):
        read_flight(raw, adapter="ga3t-raw")
    with pytest.raises(ValueError):
        register_adapter("native", convert)


def test_writer_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(DataFormatError, match="no frames"):
        write_flight(tmp_path / "f", "D", [])
    with pytest.raises(MissingFileError):
        write_flight(tmp_path / "f", "D", [Frame("a", tmp_path / "missing.png", 0.0)])
    bad = [_guide("a", 1, [[0, 0], [1, 1]]), _guide("a", 1, [[0, 0], [2, 2]])]
    with pytest.raises(DataFormatError, match="repeat"):
        write_pathguides(tmp_path / "pg.json", bad)
    with pytest.raises(DataFormatError, match="index must be an integer 1..5"):
        _guide("a", 7, [[0, 0], [1, 1]])
