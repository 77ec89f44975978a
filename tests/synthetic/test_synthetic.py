"""The synthetic sample flight: readable by every reader, self-consistent ground truth, deterministic."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from costmaps.rasterize import rasterize
from pipeline.cli import main
from scenes.classes import ClassMap
from scenes.config import load_config
from scenes.coords import apply_homography, inside_image, xy_to_rc
from scenes.errors import ConfigError
from scenes.flight import FlightData, read_flight, read_ugv_csv
from scenes.labelme import read_labelme, shapes_of_label
from scenes.pathguides import read_pathguides
from scenes.records import read_references, write_references
from scenes.trajectory import resample_polyline
from synthetic import SyntheticConfig, generate_flight, read_ground_truth
from synthetic.guides import free_distance
from tests.conftest import SAMPLE_CONFIG

CLASSES = ClassMap()


def test_every_reader_accepts_the_sample(sample_flight: Path, sample_flight_data: FlightData) -> None:
    fd = sample_flight_data
    cfg = SAMPLE_CONFIG
    assert fd.name == cfg.flight_name and len(fd.sequence) == cfg.n_frames
    assert fd.gsd_m == pytest.approx(cfg.gsd_m)
    for frame in fd.sequence:
        img = frame.load_rgb()
        assert img.shape == (cfg.height, cfg.width, 3)
    assert len(fd.annotated_frames) >= 3
    assert all(len(g) == 5 for g in fd.pathguides.values())
    assert read_pathguides(sample_flight / "pathguides.json") == fd.pathguides
    xy, src = read_ugv_csv(sample_flight / "ugv.csv", fd.frame_ids)
    assert set(xy) == set(fd.frame_ids) and set(src.values()) == {"ground_truth"}
    assert set(fd.labels) == set(fd.annotated_frames)
    rectangles = 0
    for fid, path in fd.labels.items():
        doc = read_labelme(path, sample_flight)
        assert (doc.image_height, doc.image_width) == (cfg.height, cfg.width)
        assert doc.load_image().shape == (cfg.height, cfg.width, 3)
        ugv = shapes_of_label(doc, "ugv")
        # the UGV boxed as a person would (chassis and wheels), centred on its true position
        assert len(ugv) == 1 and ugv[0].shape_type in ("rectangle", "point")
        pts = np.asarray(ugv[0].points, dtype=np.float64)
        np.testing.assert_allclose(pts.mean(axis=0), fd.ugv_xy[fid], atol=0.01)
        if ugv[0].shape_type == "rectangle":
            rectangles += 1
            side = np.abs(pts[1] - pts[0])
            assert 0.8 * cfg.px(1.0) <= side.min() and side.max() <= 1.3 * cfg.px(1.0), side
        assert set(doc.labels) - {"ugv"} <= set(CLASSES.names[1:])
    assert rectangles >= len(fd.labels) // 2
    qs = fd.queries()
    assert len(qs) == 5 * len(fd.annotated_frames)
    assert len({q.query_id for q in qs}) == len(qs)


def test_references_round_trip(sample_flight_data: FlightData, tmp_path: Path) -> None:
    refs = sample_flight_data.references()
    back = read_references(write_references(tmp_path / "r.jsonl", refs), kind="pathguide")
    assert [r.query_id for r in back] == [r.query_id for r in refs]


def test_chained_homographies_find_the_ugv(sample_flight: Path, sample_flight_data: FlightData) -> None:
    """Project the UGV at t+k into frame t by chaining H_ref_from_cur and via the world.

    Both routes and the generator's world track agree to 1e-6 px (float round-off of
    up to 8 chained 3x3 products).
    """
    gt = read_ground_truth(sample_flight)
    ids = list(gt.frame_ids)
    assert ids == sample_flight_data.frame_ids
    for fid in ids:
        assert gt.timestamp_s[fid] == sample_flight_data.sequence.frame(fid).timestamp_s
        np.testing.assert_allclose(gt.ugv_xy[fid], sample_flight_data.ugv_xy[fid], atol=1e-9)
        via_world = apply_homography(gt.H_frame_from_world[fid], gt.ugv_world[fid][None])[0]
        np.testing.assert_allclose(via_world, gt.ugv_xy[fid], atol=1e-6)
    for t in range(0, len(ids) - 8, 3):
        H = np.eye(3)
        for k in range(1, 9):
            H = H @ gt.H_ref_from_cur[(ids[t + k - 1], ids[t + k])]
            chained = apply_homography(H, gt.ugv_xy[ids[t + k]][None])[0]
            world = apply_homography(gt.H_frame_from_world[ids[t]], gt.ugv_world[ids[t + k]][None])[0]
            np.testing.assert_allclose(chained, world, atol=1e-6)
            np.testing.assert_allclose(gt.H_between(ids[t], ids[t + k]) / H[2, 2] * H[2, 2],
                                       H / H[2, 2], atol=1e-8)


def test_pathguide_1_starts_at_the_ugv_and_aims_ahead_on_the_trail(sample_flight: Path,
                                                                    sample_flight_data: FlightData) -> None:
    """PathGuide 1 is drawn from the frame alone: it starts where the person clicks the UGV
    (within 4 sigma of the largest endpoint slop), heads forward (its target is ahead of the
    UGV's later positions' start) and states the horizon it aimed at; the alternatives start
    exactly at the UGV (their sketch's start)."""
    gt = read_ground_truth(sample_flight)
    slop_px = max(a.endpoint_slop_m for a in SAMPLE_CONFIG.annotators) / SAMPLE_CONFIG.gsd_m
    ids = list(gt.frame_ids)
    for fid, guides in sample_flight_data.pathguides.items():
        g1 = guides[0]
        assert g1.index == 1 and g1.extra["annotator"] in {a.name for a in SAMPLE_CONFIG.annotators}
        assert 0 < g1.extra["horizon_s"] <= 2.0 * SAMPLE_CONFIG.lookahead_s
        assert np.hypot(*(g1.start_xy - gt.ugv_xy[fid])) <= 4 * slop_px + 1e-9
        later = ids[min(ids.index(fid) + 4, len(ids) - 1)]
        ahead = apply_homography(gt.H_between(fid, later), gt.ugv_xy[later][None])[0]
        assert np.hypot(*(g1.target_xy - ahead)) < np.hypot(*(g1.target_xy - gt.ugv_xy[fid]))
        for g in guides[1:]:
            np.testing.assert_allclose(g.start_xy, gt.ugv_xy[fid], atol=1e-9)


def _ugv_blob(img: np.ndarray, xy: np.ndarray, radius: int) -> np.ndarray:
    """Centroid (x, y) of the UGV's orange deck near ``xy``."""
    r, g, b = (img[..., c].astype(int) for c in range(3))
    orange = (r > 170) & (g > 70) & (g < 190) & (b < 90) & (r - b > 120)
    cy, cx = xy_to_rc(xy)
    win = np.zeros_like(orange)
    win[max(cy - radius, 0):cy + radius + 1, max(cx - radius, 0):cx + radius + 1] = True
    rows, cols = np.nonzero(orange & win)
    assert len(rows) >= 4, "UGV deck not found near its ground-truth position"
    weight = (r - b)[rows, cols].astype(np.float64)
    return np.array([np.average(cols, weights=weight), np.average(rows, weights=weight)])


def test_ugv_is_rendered_where_the_ground_truth_says(sample_flight_data: FlightData) -> None:
    """The orange deck's centroid lies within 1.5 px of the ground-truth UGV position
    (the deck is ~8x5 px here; blur, JPEG and shading move the colour centroid a little)."""
    radius = int(np.ceil(1.2 / SAMPLE_CONFIG.gsd_m))
    for frame in sample_flight_data.sequence.frames[::3]:
        xy = sample_flight_data.ugv_xy[frame.frame_id]
        found = _ugv_blob(frame.load_rgb(), xy, radius)
        assert np.hypot(*(found - xy)) < 1.5


def _ncc(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_ground_truth_homographies_align_the_images(sample_flight: Path,
                                                    sample_flight_data: FlightData) -> None:
    """Warping frame t+2 into frame t with the true homography matches frame t (NCC > 0.8,
    and clearly better than no warp): the homographies are right and registration is a real task."""
    gt = read_ground_truth(sample_flight)
    seq = sample_flight_data.sequence
    for t in (0, 9):
        ref, cur = seq.frames[t], seq.frames[t + 2]
        a = cv2.cvtColor(ref.load_rgb(), cv2.COLOR_RGB2GRAY).astype(np.float64)
        b = cv2.cvtColor(cur.load_rgb(), cv2.COLOR_RGB2GRAY).astype(np.float64)
        H = gt.H_between(ref.frame_id, cur.frame_id)
        warped = cv2.warpPerspective(b, H, (a.shape[1], a.shape[0]), flags=cv2.INTER_LINEAR)
        valid = cv2.warpPerspective(np.ones_like(b), H, (a.shape[1], a.shape[0])) > 0.99
        valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        static = (gt.mask(ref.frame_id) == 0) & valid
        aligned, unaligned = _ncc(a, warped, static), _ncc(a, b, static)
        assert aligned > 0.8
        assert aligned > unaligned + 0.2


def test_pathguides_keep_clear_of_obstacles(sample_flight: Path, sample_flight_data: FlightData) -> None:
    """Alternative guides keep ``guide_clearance_m`` (minus 1 px of bilinear slack) from every
    obstacle pixel of the true mask; guide 1 (the trail) stays on background throughout."""
    gt = read_ground_truth(sample_flight)
    clearance = SAMPLE_CONFIG.guide_clearance_m / SAMPLE_CONFIG.gsd_m
    for fid, guides in sample_flight_data.pathguides.items():
        mask = gt.mask(fid)
        dist = free_distance(mask)
        for g in guides:
            dense = resample_polyline(g.waypoints.xy_px, 200)
            assert inside_image(dense, SAMPLE_CONFIG.width, SAMPLE_CONFIG.height).all()
            rc = xy_to_rc(dense)
            assert np.all(mask[rc[:, 0], rc[:, 1]] == 0), f"{fid}/{g.index} crosses an obstacle"
            if g.index >= 2:
                s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
                away = s > 3 * clearance
                assert dist[rc[away, 0], rc[away, 1]].min() >= clearance - 1.0
                assert g.waypoints.length_px > 0.2 * SAMPLE_CONFIG.width


def test_labelme_matches_true_masks(sample_flight: Path, sample_flight_data: FlightData) -> None:
    """Rasterising the LabelMe polygons reproduces the true class masks (>= 98% of pixels), and
    every class the true mask shows on 3 or more pixels is labelled (a 1-2 pixel sliver of an
    object at the frame's corner is below what polygon rasterisation resolves)."""
    gt = read_ground_truth(sample_flight)
    for fid, path in sample_flight_data.labels.items():
        drawn = rasterize(path, CLASSES.names, mapping={"ugv": None})
        truth = gt.mask(fid)
        assert float((drawn == truth).mean()) >= 0.98
        ids, counts = np.unique(truth, return_counts=True)
        present = {int(c) for c, n in zip(ids, counts, strict=True) if c != 0 and n >= 3}
        assert present <= set(np.unique(drawn).tolist())


def test_classes_are_textured_not_flat(sample_flight: Path, sample_flight_data: FlightData) -> None:
    """Segmentation must be learnt: background is not one colour and several classes appear."""
    gt = read_ground_truth(sample_flight)
    seen: set[int] = set()
    for fid in sample_flight_data.annotated_frames:
        img = sample_flight_data.sequence.frame(fid).load_rgb().astype(np.float64)
        mask = gt.mask(fid)
        seen |= set(np.unique(mask).tolist())
        bg = img[mask == 0]
        assert bg.std(axis=0).min() > 8.0
    assert len(seen) >= 5


def _digest(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "scene.json":
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_deterministic_by_seed(tmp_path: Path) -> None:
    cfg = SyntheticConfig.tiny(seed=3, n_frames=9, annotate_every=4)
    a = _digest(generate_flight(tmp_path / "a", cfg))
    b = _digest(generate_flight(tmp_path / "b", cfg))
    assert a == b
    c = _digest(generate_flight(tmp_path / "c", SyntheticConfig.tiny(seed=4, n_frames=9)))
    assert a.keys() == c.keys() and a["frames/f0000.jpg"] != c["frames/f0000.jpg"]


def test_config_loads_from_yaml(tmp_path: Path) -> None:
    path = tmp_path / "sample.yaml"
    path.write_text("seed: 3\nblur_sigma: [0.1, 0.2]\nimage_format: png\n", encoding="utf-8")
    cfg = load_config(SyntheticConfig, path)
    assert cfg.seed == 3 and cfg.blur_sigma == (0.1, 0.2) and cfg.image_format == "png"
    path.write_text("seeds: 3\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="did you mean 'seed'"):
        load_config(SyntheticConfig, path)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="n_frames"):
        SyntheticConfig(n_frames=1)
    with pytest.raises(ConfigError, match="blur_sigma"):
        SyntheticConfig(blur_sigma=(2.0, 1.0))
    with pytest.raises(ConfigError, match="image_format"):
        SyntheticConfig(image_format="gif")  # type: ignore[arg-type]


def test_sample_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s"
    assert main(["sample", "--out", str(out), "--tiny", "--seed", "2", "--frames", "10",
                 "--width", "320", "--height", "180"]) == 0
    text = capsys.readouterr().out
    assert "annotated frames" in text and "ground truth" in text
    fd = read_flight(out)
    assert len(fd.sequence) == 10 and fd.sequence.frames[0].load_rgb().shape == (180, 320, 3)
    assert (out / "ground_truth" / "homographies.json").is_file()


def test_sample_command_terrain(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    out = tmp_path / "f"
    assert main(["sample", "--out", str(out), "--tiny", "--terrain", "farm", "--frames", "10"]) == 0
    scene = json.loads((out / "ground_truth" / "scene.json").read_text())
    assert scene["config"]["terrain"] == "farm" and scene["config"]["barrier_factor"] == 4.0
    assert scene["config"]["n_frames"] == 10  # the options still win
    assert main(["sample", "--out", str(tmp_path / "g"), "--tiny", "--terrain", "jungle"]) == 1
    assert "forest" in capsys.readouterr().err  # the kinds are named
