"""Real footage in: DJI SRT parsing, video ingest (selection, PTS, resume, refusals), LabelMe
ingest/export, symlinked frames and PathGuides files as queries."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import ingest.video as video_mod
from ingest.labelme import (
    LabelMeEntriesError,
    LabelMeIngestConfig,
    export_labelme,
    ingest_labelme,
)
from ingest.pathguides import flight_of_pathguides, is_pathguides_file
from ingest.srt import parse_srt
from ingest.validate import validate_flight
from ingest.video import PROGRESS_FILE, VideoIngestConfig, ingest_video
from registration.motion import frame_attitude, pair_model
from registration.stage import load_queries
from scenes.errors import DataFormatError, MissingFileError
from scenes.flight import inside_folder, read_flight
from scenes.frames import Frame
from scenes.labelme import read_labelme
from scenes.pathguides import read_pathguides
from tests.scenes.footage import (
    FRAME_H,
    FRAME_W,
    annotation_shapes,
    camera_offset,
    ground_image,
    labelme_json,
    srt_text,
    write_footage,
    write_labelme_folder,
    write_video,
)

# ----------------------------------------------------------------------------- SRT

SPAN = "1\n00:00:00,000 --> 00:00:00,033\n"


@pytest.mark.parametrize("body, expected", [
    ('<font size="28">FrameCnt: 1, DiffTime: 33ms\n2023-05-01 10:00:00.000\n[iso : 100] '
     "[latitude: 22.123456] [longitude: 113.987654] [rel_alt: 1.300 abs_alt: 12.000] "
     "[gb_yaw: -170.5 gb_pitch: -89.9 gb_roll: 0.1]</font>",
     {"lat": 22.123456, "lon": 113.987654, "alt_m": 1.3, "abs_alt_m": 12.0,
      "gimbal_yaw_deg": -170.5, "gimbal_pitch_deg": -89.9, "gimbal_roll_deg": 0.1,
      "heading_deg": 189.5}),
    ("[latitude : 22.1] [longtitude : 113.9] [altitude: 100.5]",  # Mavic 2 spacing and typo
     {"lat": 22.1, "lon": 113.9, "abs_alt_m": 100.5, "alt_m": None, "gimbal_pitch_deg": None}),
    ("HOME(131.1660,-25.2088) 2017.07.29 15:18:50\nGPS(131.1660,-25.2088,14) BAROMETER:4.6",
     {"lat": -25.2088, "lon": 131.166, "abs_alt_m": 14.0, "alt_m": 4.6}),
    ("F/2.2, SS 206.65, ISO 100, EV 0, GPS (-122.4000, 37.7000, 19), D 23.94m, H 13.70m, H.S 0.00m/s",
     {"lat": 37.7, "lon": -122.4, "alt_m": 13.7}),
])
def test_srt_forms_of_several_dji_models(body: str, expected: dict[str, float | None]) -> None:
    rec = parse_srt(SPAN + body + "\n").records[0]
    for key, value in expected.items():
        got = getattr(rec, key)
        assert (got is None) if value is None else got == pytest.approx(value), key


def test_srt_gps_order_latlon_and_a_wrong_order_is_named() -> None:
    m300 = SPAN + "2022.06.21 16:06:17\nGPS(36.6146,-122.1120,0.0M) BAROMETER:0.3M\n"
    rec = parse_srt(m300, gps_order="latlon").records[0]
    assert (rec.lat, rec.lon, rec.abs_alt_m, rec.alt_m) == (36.6146, -122.112, 0.0, 0.3)
    with pytest.raises(DataFormatError, match=r"latitude -122.112 is outside .*latlon"):
        parse_srt(m300, "x.srt")


def test_srt_lookup_and_cover() -> None:
    tel = parse_srt(srt_text(5, fps=5.0), "a.srt")
    assert len(tel.records) == 5 and tel.span_s == (0.0, 1.0)
    assert tel.at(0.45) is tel.records[2] and tel.at(0.0) is tel.records[0]
    assert tel.at(1.05) is None and tel.at(1.05, tolerance_s=0.1) is tel.records[4]
    tel.require_cover([0.0, 0.5, 0.99], 0.0, "frames")
    with pytest.raises(DataFormatError, match=r"a.srt: does not cover the video: 1 of 2 frames.*"
                                              r"t = 1.400 s.*0.000..1.000 s"):
        tel.require_cover([0.2, 1.4], 0.1, "frames")
    with pytest.raises(DataFormatError, match="not an SRT file"):
        parse_srt("just some subtitles\n", "b.srt")


# ----------------------------------------------------------------------------- video

@pytest.fixture()
def footage(tmp_path: Path):  # type: ignore[no-untyped-def]
    return write_footage(tmp_path / "card", n_frames=10, fps=5.0)


def test_video_ingest_every_n_with_pts_and_srt_telemetry(footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    res = ingest_video(footage.video, tmp_path / "F", VideoIngestConfig(every=3), srt=footage.srt,
                       progress=False)
    fd = read_flight(tmp_path / "F")
    assert fd.frame_ids == ["f000000", "f000003", "f000006", "f000009"]
    assert [f.timestamp_s for f in fd.sequence] == pytest.approx([0.0, 0.6, 1.2, 1.8])
    f3 = fd.sequence.frame("f000003")
    assert (f3.lat, f3.lon, f3.alt_m, f3.abs_alt_m) == pytest.approx((22.50003, 113.90006, 40.1, 85.3))
    assert (f3.gimbal_pitch_deg, f3.gimbal_roll_deg, f3.gimbal_yaw_deg, f3.heading_deg) == \
        pytest.approx((-90.0, 0.0, -12.5, 347.5))
    assert res.frame_size == (FRAME_H, FRAME_W) and fd.meta["camera"] == {"width": FRAME_W, "height": FRAME_H}
    validate_flight(fd)
    # frame content is the video's (mp4v is lossy: compare coarsely with the source crop)
    x0, y0 = (int(v) for v in camera_offset(3))
    src = ground_image()[y0:y0 + FRAME_H, x0:x0 + FRAME_W].astype(float)
    assert np.abs(cv2.imread(str(f3.path)).astype(float) - src).mean() < 12.0


@pytest.mark.parametrize("cfg, ids", [
    (VideoIngestConfig(fps=2.0), ["f000000", "f000003", "f000005", "f000008"]),
    (VideoIngestConfig(start_s=0.4, end_s=1.2), [f"f{i:06d}" for i in range(2, 7)]),
    (VideoIngestConfig(every=2, start_s=0.2), ["f000001", "f000003", "f000005", "f000007", "f000009"]),
])
def test_video_selection(cfg: VideoIngestConfig, ids: list[str], footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ingest_video(footage.video, tmp_path / "F", cfg, progress=False)
    fd = read_flight(tmp_path / "F")
    assert fd.frame_ids == ids
    assert [f.timestamp_s for f in fd.sequence] == pytest.approx([int(i[1:]) * 0.2 for i in ids])


def test_killed_ingest_resumes_where_it_stopped(footage, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    calls = {"n": 0}
    real = video_mod.atomic_write_bytes

    def dies_on_the_fifth(path, data):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt  # as a kill would, between two frames
        return real(path, data)

    monkeypatch.setattr(video_mod, "atomic_write_bytes", dies_on_the_fifth)
    out = tmp_path / "F"
    with pytest.raises(KeyboardInterrupt):
        ingest_video(footage.video, out, VideoIngestConfig(), srt=footage.srt, progress=False)
    assert not (out / "frames.csv").exists() and len(list((out / "frames").glob("*.jpg"))) == 4
    before = {p.name: p.stat().st_mtime_ns for p in (out / "frames").glob("*.jpg")}
    with (out / PROGRESS_FILE).open("a") as fh:
        fh.write('{"frame_id": "f0000')  # and a torn last line
    monkeypatch.setattr(video_mod, "atomic_write_bytes", real)
    res = ingest_video(footage.video, out, VideoIngestConfig(), srt=footage.srt, progress=False)
    assert (res.n_frames, res.n_written) == (10, 6)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "frames").glob("*.jpg") if p.name in before} == before
    fresh = ingest_video(footage.video, tmp_path / "G", VideoIngestConfig(), srt=footage.srt, progress=False)
    assert fresh.n_written == 10
    assert (out / "frames.csv").read_text() == (tmp_path / "G" / "frames.csv").read_text()
    # a rerun with the same settings and SRT changes nothing
    mtime = (out / "frames.csv").stat().st_mtime_ns
    again = ingest_video(footage.video, out, VideoIngestConfig(), srt=footage.srt, progress=False)
    assert (again.n_written, again.rewrote_csv) == (0, False)
    assert (out / "frames.csv").stat().st_mtime_ns == mtime


def test_other_settings_are_refused_unless_overwrite(footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "F"
    ingest_video(footage.video, out, VideoIngestConfig(every=2), progress=False)
    with pytest.raises(DataFormatError, match=r"other settings \(differs in: every\).*--overwrite"):
        ingest_video(footage.video, out, VideoIngestConfig(every=5), progress=False)
    ingest_video(footage.video, out, VideoIngestConfig(every=5), overwrite=True, progress=False)
    assert read_flight(out).frame_ids == ["f000000", "f000005"]
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["f000000.jpg", "f000005.jpg"]


def test_unreadable_truncated_and_uncovered_video(footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(MissingFileError):
        ingest_video(tmp_path / "none.mp4", tmp_path / "F", progress=False)
    junk = tmp_path / "junk.mov"
    junk.write_bytes(b"\x00\x01 definitely not a video" * 10)
    with pytest.raises(DataFormatError, match="cannot be opened as a video"):
        ingest_video(junk, tmp_path / "F", progress=False)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(footage.video.read_bytes()[:4000])
    with pytest.raises(DataFormatError, match=r"no index \('moov' box\)"):
        ingest_video(cut, tmp_path / "F", progress=False)
    avi = write_video(tmp_path / "full.avi", 20, fourcc="MJPG")
    short = tmp_path / "short.avi"
    short.write_bytes(avi.read_bytes()[: avi.stat().st_size // 2])
    with pytest.raises(DataFormatError, match=r"truncated video stream: decoding stopped after \d+ "
                                              r"frames .* declares 20 frames.*--allow-truncated"):
        ingest_video(short, tmp_path / "T", progress=False)
    kept = ingest_video(short, tmp_path / "T", VideoIngestConfig(allow_truncated=True), progress=False)
    assert 3 <= kept.n_frames < 18 and kept.notes and "truncated" in kept.notes[0]
    srt = tmp_path / "late.srt"
    srt.write_text("1\n00:00:05,000 --> 00:00:09,000\n[latitude: 22.5] [longitude: 113.9]\n")  # another clip's
    with pytest.raises(DataFormatError, match="does not cover the video"):
        ingest_video(footage.video, tmp_path / "S", srt=srt, progress=False)
    assert not (tmp_path / "S" / "frames.csv").exists()


def test_gimbal_columns_choose_the_motion_model(tmp_path: Path) -> None:
    nadir = Frame("a", tmp_path / "a.jpg", 0.0, gimbal_pitch_deg=-90.0, gimbal_roll_deg=0.0)
    nadir2 = Frame("b", tmp_path / "b.jpg", 0.2, gimbal_pitch_deg=-89.8, gimbal_roll_deg=0.1)
    oblique = Frame("c", tmp_path / "c.jpg", 0.4, gimbal_pitch_deg=-60.0, gimbal_roll_deg=0.0)
    a, b, c = frame_attitude(nadir), frame_attitude(nadir2), frame_attitude(oblique)
    assert a is not None and a.source == "dji-srt" and a.pitch_deg == 0.0
    assert pair_model(a, b, 0.5)[0] == "affine"
    assert pair_model(b, c, 0.5)[0] == "homography"
    cv2.imwrite(str(tmp_path / "plain.png"), np.zeros((8, 8, 3), np.uint8))
    assert frame_attitude(Frame("p", tmp_path / "plain.png", 0.0)) is None  # no columns, no XMP


# ----------------------------------------------------------------------------- LabelMe

def _labelme_with_images(folder: Path, n: int, guided: tuple[int, ...]) -> Path:
    """A LabelMe folder as annotators leave it: images beside their JSONs."""
    write_labelme_folder(folder, n, guided)
    ground = ground_image()
    for i in range(n):
        x0, y0 = (int(v) for v in camera_offset(i))
        cv2.imwrite(str(folder / f"f{i:06d}.jpg"), ground[y0:y0 + FRAME_H, x0:x0 + FRAME_W])
    return folder


def _shapes(path: Path) -> list[tuple[str, str, list[list[float]]]]:
    doc = read_labelme(path, check_image=False)
    return sorted((s.label, s.shape_type, np.round(s.points, 6).tolist()) for s in doc.shapes)


def test_labelme_round_trip_through_ingest_and_export(tmp_path: Path) -> None:
    src = _labelme_with_images(tmp_path / "lm", 6, guided=(0, 3))
    res = ingest_labelme(src, tmp_path / "F", LabelMeIngestConfig(name="LM"))
    assert res.created and (res.n_files, res.n_labels, res.n_pathguides, res.n_ugv) == (6, 2, 4, 6)
    fd = read_flight(tmp_path / "F")
    assert fd.name == "LM" and fd.annotated_frames == ["f000000", "f000003"]
    g1 = fd.pathguides["f000003"][0]
    want = next(s for s in annotation_shapes(3, guide=True) if s["label"] == "pathguide_1")
    assert g1.index == 1 and np.allclose(g1.waypoints.xy_px, want["points"])
    assert np.allclose(g1.start_xy, fd.ugv_xy["f000003"])  # drawn from the UGV's position
    assert sorted(fd.labels) == ["f000000", "f000003"]
    assert {s.label for s in read_labelme(fd.labels["f000000"], fd.root).shapes} == {"tree", "ugv"}
    validate_flight(fd)

    out = export_labelme(tmp_path / "F", tmp_path / "review")
    assert out.n_files == 6 and out.n_pathguides == 4
    for i in range(6):  # the exported files say what the annotators drew
        name = f"f{i:06d}.json"
        assert _shapes(tmp_path / "review" / name) == _shapes(src / name)
        assert (tmp_path / "review" / f"f{i:06d}.jpg").is_file()
    ingest_labelme(tmp_path / "review", tmp_path / "F2", LabelMeIngestConfig(name="LM"))
    assert (tmp_path / "F2" / "pathguides.json").read_text() == (tmp_path / "F" / "pathguides.json").read_text()
    assert (tmp_path / "F2" / "ugv.csv").read_text() == (tmp_path / "F" / "ugv.csv").read_text()
    for fid in ("f000000", "f000003"):
        assert _shapes(tmp_path / "F2" / "labels" / f"{fid}.json") == _shapes(fd.labels[fid])

    # "reference" export points imagePath at the flight's frames; a custom pattern is used both ways
    cfg = LabelMeIngestConfig(pathguide_pattern="PG{index}")
    ref = export_labelme(tmp_path / "F", tmp_path / "ref", config=cfg, images="reference")
    doc = json.loads(ref.files[0].read_text())
    assert doc["imagePath"] == "../F/frames/f000000.jpg"
    assert {s["label"] for s in doc["shapes"]} == {"tree", "ugv", "PG1", "PG2"}
    ingest_labelme(tmp_path / "ref", tmp_path / "F", cfg)  # into the existing flight: unchanged
    assert read_pathguides(tmp_path / "F" / "pathguides.json") == fd.pathguides


def test_labelme_into_a_video_flight_replaces_per_frame(footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    flight = tmp_path / "F"
    ingest_video(footage.video, flight, VideoIngestConfig(), progress=False)
    ingest_labelme(write_labelme_folder(tmp_path / "a", 10, (0, 3)), flight)
    assert read_flight(flight).annotated_frames == ["f000000", "f000003"]
    again = tmp_path / "b"  # frame 3 re-annotated without guides, frame 6 newly with them
    again.mkdir()
    for i, guide in ((3, False), (6, True)):
        (again / f"f{i:06d}.json").write_text(labelme_json(f"f{i:06d}.jpg", annotation_shapes(i, guide=guide)))
    ingest_labelme(again, flight)
    fd = read_flight(flight)
    assert fd.annotated_frames == ["f000000", "f000006"]
    assert sorted(fd.labels) == ["f000000", "f000006"] and len(fd.ugv_xy) == 10


def _bad(folder: Path, name: str, shapes: list[dict[str, object]], image: str | None = None, **kw: int) -> None:
    (folder / f"{name}.json").write_text(labelme_json(image or f"{name}.jpg", shapes, **kw))


UGV = {"label": "ugv", "shape_type": "point", "points": [[100.0, 100.0]]}
LINE = [[10.0, 10.0], [50.0, 60.0]]


@pytest.mark.parametrize("case, write, expect", [
    ("not_linestrip", lambda d: _bad(d, "f000001", [{"label": "pathguide_1", "shape_type": "polygon",
                                                    "points": [[1, 1], [9, 1], [9, 9]]}]),
     r"f000001.json: shape 0 \(label 'pathguide_1', polygon\): a PathGuide must be a linestrip"),
    ("index_out_of_range", lambda d: _bad(d, "f000001", [{"label": "pathguide_7", "shape_type": "linestrip",
                                                         "points": LINE}]),
     r"PathGuide index 7 is outside 1..5"),
    ("index_twice", lambda d: _bad(d, "f000001", [{"label": "pathguide_2", "shape_type": "linestrip",
                                                  "points": LINE}] * 2),
     r"shape 1 .*PathGuide index 2 already drawn as shape 0"),
    ("guide_outside", lambda d: _bad(d, "f000001", [{"label": "pathguide_1", "shape_type": "linestrip",
                                                    "points": [[900, 900], [950, 990]]}]),
     r"the PathGuide lies entirely outside the 320x240 image"),
    ("looks_like_guide", lambda d: _bad(d, "f000001", [{"label": "PathGuide 1", "shape_type": "linestrip",
                                                       "points": LINE}]),
     r"label 'PathGuide 1'.*looks like a PathGuide but does not match the pattern 'pathguide_\{index\}'"),
    ("two_ugvs", lambda d: _bad(d, "f000001", [UGV, UGV]), r"f000001.json: 2 UGV shapes"),
    ("ugv_polygon", lambda d: _bad(d, "f000001", [{"label": "ugv", "shape_type": "linestrip",
                                                  "points": LINE}]),
     r"the UGV must be a point, rectangle or circle"),
    ("ugv_outside", lambda d: _bad(d, "f000001", [{"label": "ugv", "shape_type": "point",
                                                  "points": [[-40.0, 10.0]]}]),
     r"the UGV at \[-40.0, 10.0\] lies outside the 320x240 image"),
    ("class_outside", lambda d: _bad(d, "f000001", [{"label": "tree", "points": [[-90, -90], [-50, -90], [-50, -50]]}]),
     r"label 'tree', polygon\): lies entirely outside"),
    ("no_frame", lambda d: _bad(d, "zzz", [UGV], image="zzz.jpg"), r"zzz.json: matches no frame of"),
    ("twice", lambda d: (_bad(d, "f000001", [UGV]), _bad(d, "copy", [UGV], image="f000001.jpg")),
     r"frame 'f000001' is annotated twice"),
    ("size", lambda d: _bad(d, "f000001", [UGV], w=640, h=480),
     r"imageWidth x imageHeight is 640x480 but frame 'f000001' is 320x240"),
    ("not_json", lambda d: (d / "f000001.json").write_text("{oops"), r"f000001.json:1: malformed JSON"),
])
def test_bad_labelme_entries_one_line_each_nothing_written(case: str, write, expect: str,  # type: ignore[no-untyped-def]
                                                          footage, tmp_path: Path) -> None:
    flight = tmp_path / "F"
    ingest_video(footage.video, flight, VideoIngestConfig(), progress=False)
    folder = tmp_path / "lm"
    folder.mkdir()
    _bad(folder, "f000002", annotation_shapes(2, guide=True))  # a good file beside the bad one
    write(folder)
    with pytest.raises(LabelMeEntriesError) as info:
        ingest_labelme(folder, flight)
    lines = str(info.value).splitlines()
    assert lines[0].endswith("1 bad LabelMe entry; nothing was written (fix them and rerun):")
    assert len(lines) == 2 and len(info.value.problems) == 1, lines
    import re
    assert re.search(expect, lines[1]), lines[1]
    assert "Fix:" in lines[1] or case == "not_json"
    assert not (flight / "labels").exists() and not (flight / "pathguides.json").exists()


def test_many_bad_entries_are_all_listed(footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    flight = tmp_path / "F"
    ingest_video(footage.video, flight, VideoIngestConfig(), progress=False)
    folder = tmp_path / "lm"
    folder.mkdir()
    _bad(folder, "f000001", [UGV, UGV, {"label": "pathguide_9", "shape_type": "linestrip", "points": LINE}])
    _bad(folder, "nope", [UGV])
    with pytest.raises(LabelMeEntriesError) as info:
        ingest_labelme(folder, flight)
    assert len(info.value.problems) == 3 and str(info.value).count("\n") == 3


# ----------------------------------------------------------------------------- papercuts

def test_symlinked_frames_are_accepted_and_dotdot_is_not(footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    made = tmp_path / "made"
    ingest_video(footage.video, made, VideoIngestConfig(), progress=False)
    ingest_labelme(write_labelme_folder(tmp_path / "lm", 10, (0, 3)), made)
    disk = tmp_path / "other_disk"
    (made / "frames").rename(disk)
    # 1. frames/ itself a link to another disk
    (made / "frames").symlink_to(disk, target_is_directory=True)
    fd = read_flight(made)
    validate_flight(fd)
    assert fd.sequence.frames[0].path == made / "frames" / "f000000.jpg"
    # 2. a frames/ folder of links, one per image
    (made / "frames").unlink()
    (made / "frames").mkdir()
    for p in disk.iterdir():
        (made / "frames" / p.name).symlink_to(p)
    validate_flight(read_flight(made))
    # entries still may not climb out with .. or be absolute
    csv = (made / "frames.csv").read_text()
    for bad, msg in (("../other_disk/f000000.jpg", "leaves the flight folder"),
                     ("f000000.jpg/../../../other_disk/f000000.jpg", "leaves the flight folder"),
                     (str(disk / "f000000.jpg"), "is absolute")):
        (made / "frames.csv").write_text(csv.replace("f000000,f000000.jpg", f"f000000,{bad}", 1))
        with pytest.raises(DataFormatError, match=msg):
            read_flight(made)
    assert inside_folder(made, "frames/a/../b.jpg") == made / "frames" / "b.jpg"
    assert inside_folder(made, "frames/../../x.jpg") is None


def test_a_flights_pathguides_json_is_a_query_source(footage, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    flight = tmp_path / "F"
    ingest_video(footage.video, flight, VideoIngestConfig(name="F"), progress=False)
    ingest_labelme(write_labelme_folder(tmp_path / "lm", 10, (0, 3)), flight)
    pg = flight / "pathguides.json"
    assert is_pathguides_file(pg) and not is_pathguides_file(flight) and not is_pathguides_file(flight / "ugv.csv")
    ids = [q.query_id for q in load_queries(flight, index=None)]
    assert [q.query_id for q in load_queries(pg, index=None)] == ids == \
        ["F/f000000/1", "F/f000000/2", "F/f000003/1", "F/f000003/2"]
    # another PathGuides file beside flight.json brings its own guides
    doc = json.loads(pg.read_text())
    del doc["frames"]["f000003"]
    (flight / "pathguides_v2.json").write_text(json.dumps(doc))
    assert [q.query_id for q in load_queries(flight / "pathguides_v2.json")] == ["F/f000000/1"]
    lone = tmp_path / "elsewhere" / "pathguides.json"
    lone.parent.mkdir()
    lone.write_text(pg.read_text())
    with pytest.raises(DataFormatError, match="holds no flight.json"):
        flight_of_pathguides(lone)
    assert os.path.samefile(flight_of_pathguides(pg).root, flight)
