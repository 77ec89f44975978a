"""Accuracy on the synthetic sample flight against its ground truth (the issue's done-when).

Tolerances: median corner error of consecutive pairs <= 0.3 px (frame pixels), and the
executed track over a 30-frame chain within ADE <= 2 px of the ground-truth track (the
true UGV positions carried back through the true homographies).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from registration import corner_error_px
from registration.config import SequenceConfig
from registration.localise import TrackerConfig, track_template, ugv_from_csv, ugv_from_labelme
from registration.stage import register_folder
from registration.store import open_sequence
from registration.tracks import TrackConfig, executed_track
from scenes.coords import apply_homography
from synthetic import SyntheticConfig, generate_flight, read_ground_truth

CHAIN = 30


@pytest.fixture(scope="module")
def long_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny-config flight long enough for a 30-frame chain (32 frames of 480x270)."""
    cfg = dataclasses.replace(SyntheticConfig.tiny(seed=11), n_frames=CHAIN + 2)
    return generate_flight(tmp_path_factory.mktemp("long_flight") / "flight", cfg)


@pytest.fixture(scope="module")
def registered(long_flight: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("long_reg")
    reg, _ = register_folder(long_flight, out, SequenceConfig(cycle_checks=False), progress=False)
    return reg, out


def test_consecutive_pairs_match_ground_truth(long_flight: Path, registered) -> None:
    reg, _ = registered
    gt = read_ground_truth(long_flight)
    errs = []
    for lk in reg.consecutive():
        assert lk.result.ok, (lk.ref, lk.cur, lk.result.reason)
        w, h = reg.frame_sizes[lk.cur]
        errs.append(corner_error_px(lk.result.H_ref_from_cur, gt.H_ref_from_cur[(lk.ref, lk.cur)], w, h))
    assert np.median(errs) <= 0.3
    assert max(errs) < 1.0
    assert len(reg.chains) == 1 and not reg.gaps


def _truth_track(gt, ids: list[str], n: int) -> np.ndarray:
    return np.array([apply_homography(gt.H_between(ids[0], f), gt.ugv_xy[f][None])[0] for f in ids[:n]])


def test_executed_track_over_30_frames(long_flight: Path, registered) -> None:
    reg, _ = registered
    gt = read_ground_truth(long_flight)
    ids = list(reg.frame_ids)
    obs = ugv_from_csv(long_flight / "ugv.csv", ids)
    tr = executed_track(reg, ids[0], obs, config=TrackConfig(max_frames=CHAIN))
    assert tr.ok, tr.reason
    truth = _truth_track(gt, ids, CHAIN + 1)
    pts = tr.trajectory.xy_px
    assert len(pts) >= 20  # the camera follows the UGV: most of the 31 positions stay in frame 0
    ade = float(np.mean(np.linalg.norm(pts - truth[:len(pts)], axis=1)))
    assert ade <= 2.0
    prov = tr.trajectory.meta["provenance"]
    assert prov[0]["frame"] == ids[0] and prov[0]["hops"] == 0
    assert {p["quality"] for p in prov} == {"ok"}


def test_recovered_tracks_of_every_planning_frame_match_the_true_tracks(long_flight: Path, registered) -> None:
    """The executed references `udav tracks` writes for PathGuide 1 of every planning frame,
    point by point against the true track (synthetic.truth.executed_track_errors, the
    report's "Recovered executed track" section): median <= 0.5 px, every point <= 3 px."""
    from registration.stage import tracks_for
    from scenes.records import read_references
    from synthetic.truth import executed_track_errors

    _, reg_dir = registered
    out = reg_dir / "tracks.jsonl"
    tracks_for(long_flight, reg_dir, long_flight, out, index=1)
    refs = read_references(out)
    gt = read_ground_truth(long_flight)
    assert len(refs) >= 3
    errs = np.concatenate([executed_track_errors(gt, r.frame_id, r.waypoints, r.extra["provenance"])
                           for r in refs])
    assert np.median(errs) <= 0.5 and errs.max() <= 3.0


def test_template_tracker_follows_the_ugv(long_flight: Path, registered) -> None:
    reg, _ = registered
    gt = read_ground_truth(long_flight)
    src = open_sequence(long_flight)
    ids = src.frame_ids

    def step(a: str, b: str):
        c = reg.H_between(a, b)
        return None if c is None else c.H_ref_from_cur

    obs = track_template(ids, src.load, step, ids[0], gt.ugv_xy[ids[0]], TrackerConfig())
    ok = [f for f in ids if obs[f].ok]
    assert len(ok) >= 0.8 * len(ids)
    errs = [float(np.linalg.norm(obs[f].xy_px - gt.ugv_xy[f])) for f in ok]
    assert np.median(errs) < 1.5
    tr = executed_track(reg, ids[0], obs, config=TrackConfig(max_frames=CHAIN))
    truth = _truth_track(gt, ids, CHAIN + 1)
    frames = [p["frame"] for p in tr.trajectory.meta["provenance"]]
    ref = np.array([truth[ids.index(f)] for f in frames])
    assert float(np.mean(np.linalg.norm(tr.trajectory.xy_px - ref, axis=1))) <= 2.0


def test_labelme_ugv_points_match_truth(long_flight: Path) -> None:
    src = open_sequence(long_flight)
    gt = read_ground_truth(long_flight)
    obs = ugv_from_labelme(src.flight.labels, src.frame_ids)
    annotated = [f for f in src.frame_ids if obs[f].ok]
    assert annotated and all(np.linalg.norm(obs[f].xy_px - gt.ugv_xy[f]) < 0.05 for f in annotated)
    not_annotated = [f for f in src.frame_ids if not obs[f].ok]
    assert not_annotated and all(obs[f].status == "missing" and obs[f].reason for f in not_annotated)


def test_cli_register_and_tracks_on_the_sample_flight(sample_flight: Path, tmp_path: Path) -> None:
    from pipeline.cli import main
    from scenes.records import read_references

    out = tmp_path / "reg"
    assert main(["register", "--sequence", str(sample_flight), "--out", str(out), "--quiet",
                 "--no-cycle-checks"]) == 0
    doc = json.loads((out / "homographies.json").read_text())
    pair = doc["pairs"][0]
    assert {"ref_frame", "cur_frame", "H_ref_from_cur", "n_inliers", "rmse_px", "status", "reason",
            "config_hash"} <= set(pair)
    assert pair["status"] == "ok" and np.asarray(pair["H_ref_from_cur"]).shape == (3, 3)
    assert len(doc["pairs"]) == len(doc["frames"]) - 1
    refs = tmp_path / "executed.jsonl"
    assert main(["tracks", "--sequence", str(sample_flight), "--registration", str(out), "--queries",
                 str(sample_flight), "--out", str(refs)]) == 0
    records = read_references(refs, kind="executed")
    status = json.loads(Path(str(refs) + ".status.json").read_text())
    assert records and len(status) >= len(records)
    assert all(r.query_id.endswith("/1") for r in records)
    assert all(r.kind == "executed" and len(r.waypoints) >= 2 for r in records)
    # resumable: the second run reuses every registration
    assert main(["register", "--sequence", str(sample_flight), "--out", str(out), "--quiet",
                 "--no-cycle-checks"]) == 0
    again = json.loads((out / "homographies.json").read_text())
    assert again["meta"]["reused_links"] == len(again["pairs"]) + len(again["links"])


def test_cli_reports_user_errors_in_one_line(tmp_path: Path, capsys) -> None:
    from pipeline.cli import main

    assert main(["register", "--sequence", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "sequence folder not found" in err and len(err.strip().splitlines()) == 1
