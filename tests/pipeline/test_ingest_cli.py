"""`udav ingest`: an MP4 + DJI SRT the test writes, LabelMe annotations, then `udav run` end to end;
and the one-line refusals of bad footage through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.layout import RunLayout
from scenes.flight import read_flight
from tests.scenes.footage import (
    camera_offset,
    ugv_ground,
    write_footage,
    write_labelme_folder,
    write_video,
)


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_video_and_labelme_ingest_give_a_flight_udav_run_takes_end_to_end(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    footage = write_footage(tmp_path / "card", n_frames=10, fps=5.0)
    flight = tmp_path / "flights" / "D1"
    rc, out, err = _run(capsys, ["ingest", "video", str(footage.video), "--srt", str(footage.srt),
                                 "--out", str(flight), "--name", "D1", "--no-progress"])
    assert rc == 0, err
    assert "10 frames of 320x240 px" in out and "telemetry" in out
    labels = write_labelme_folder(tmp_path / "labelme", footage.n_frames)
    rc, out, err = _run(capsys, ["ingest", "labelme", str(labels), "--out", str(flight)])
    assert rc == 0, err
    assert "3 label file(s), 6 PathGuide(s), 10 UGV position(s)" in out

    fd = read_flight(flight)
    assert fd.name == "D1" and len(fd.frame_ids) == 10
    assert fd.annotated_frames == ["f000000", "f000003", "f000006"]
    assert fd.sequence.frames[4].gimbal_pitch_deg == -90.0
    assert fd.sequence.frames[4].timestamp_s == pytest.approx(0.8)

    cfg = tmp_path / "run.yaml"
    cfg.write_text(yaml.safe_dump({
        "name": "ingest-e2e", "flights": [{"path": str(flight), "n_test_frames": 1}],
        "split": {"block_size": 1, "val_fraction": 0.0},
        "segmentation": {"enabled": False, "source": "labels"},
        "planners": {"classical_udav": {"enabled": False}},
        "robot_radius_m": None, "m": 16}))
    run = tmp_path / "run"
    rc, out, err = _run(capsys, ["run", str(cfg), "--out", str(run)])
    assert rc == 0, out[-2000:] + err[-2000:]
    done = [ln.split()[1] for ln in out.splitlines() if ln.startswith("[done]")]
    assert done == ["data", "split", "register", "tracks", "costmap", "plan_human", "plan_astar", "score",
                    "report"]

    # registration used the SRT's nadir gimbal for the affine model, every pair registered
    reg = json.loads((run / "register" / "D1" / "homographies.json").read_text())
    pairs = reg["pairs"]
    assert len(pairs) == 9
    assert all("dji-srt" in p["details"]["motion_model"] and "affine" in p["details"]["motion_model"]
               for p in pairs), [p["details"].get("motion_model") for p in pairs]
    # the executed track, carried back into the test frame through the chained homographies,
    # is where the UGV really drove (known answer: the sprite's ground positions)
    layout = RunLayout(run)
    executed = [json.loads(ln) for ln in layout.tracks.references.read_text().splitlines()]
    assert len(executed) == 1 and executed[0]["kind"] == "executed"
    rec = executed[0]
    i0 = int(rec["frame_id"][1:])
    truth = np.array([ugv_ground(k) - camera_offset(i0) for k in range(i0, 10)])
    got = np.asarray(rec["waypoints"], dtype=float)
    err_px = np.min(np.linalg.norm(got[:, None] - truth[None], axis=2), axis=1)
    assert len(got) >= 2 and float(err_px.max()) < 2.0, err_px
    assert any(layout.score.dir.rglob("*.csv"))
    assert layout.report.dir.is_dir() and (run / "report.md").is_file()


@pytest.mark.parametrize("case", ["not_a_video", "no_moov", "truncated_avi", "srt_short"])
def test_bad_footage_is_one_line_and_exit_1(case: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    footage = write_footage(tmp_path / "card", n_frames=10)
    video, extra = footage.video, ["--srt", str(footage.srt)]
    if case == "not_a_video":
        video = tmp_path / "notes.mp4"
        video.write_text("not a video\n")
        extra, expect = [], "cannot be opened as a video"
    elif case == "no_moov":
        video = tmp_path / "cut.mp4"
        data = footage.video.read_bytes()
        video.write_bytes(data[: len(data) // 2])
        extra, expect = [], "no index ('moov' box)"
    elif case == "truncated_avi":
        full = write_video(tmp_path / "full.avi", 20, fourcc="MJPG")
        video = tmp_path / "cut.avi"
        data = full.read_bytes()
        video.write_bytes(data[: len(data) // 2])
        extra, expect = [], "truncated video stream"
    else:
        footage.srt.write_text(footage.srt.read_text().split("\n6\n")[0])  # blocks 1..5 of 10
        expect = "does not cover the video"
    rc, out, err = _run(capsys, ["ingest", "video", str(video), *extra, "--out", str(tmp_path / "F"),
                                 "--no-progress"])
    assert rc == 1
    line = [ln for ln in err.splitlines() if ln.startswith("udav ingest: error:")]
    assert len(line) == 1 and expect in line[0] and "Fix:" in line[0], err


def test_tracks_queries_accepts_a_flights_pathguides_json(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    footage = write_footage(tmp_path / "card", n_frames=8)
    flight = tmp_path / "F"
    assert main(["ingest", "video", str(footage.video), "--srt", str(footage.srt), "--out", str(flight),
                 "--no-progress"]) == 0
    assert main(["ingest", "labelme", str(write_labelme_folder(tmp_path / "lm", 8, (0,))),
                 "--out", str(flight)]) == 0
    assert main(["register", "--sequence", str(flight), "--out", str(tmp_path / "reg")]) == 0
    outs = {}
    for name, queries in (("folder", flight), ("pathguides", flight / "pathguides.json")):
        rc, out, err = _run(capsys, ["tracks", "--sequence", str(flight), "--registration",
                                     str(tmp_path / "reg"), "--queries", str(queries),
                                     "--out", str(tmp_path / f"{name}.jsonl")])
        assert rc == 0, err
        outs[name] = (tmp_path / f"{name}.jsonl").read_text()
    assert outs["folder"] == outs["pathguides"] and outs["folder"].count("\n") == 1
