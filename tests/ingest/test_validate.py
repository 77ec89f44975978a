"""Up-front flight validation: each bad input gives one DataFormatError line naming file and value."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from PIL import Image

from costmaps.config import CostConfig
from costmaps.io import check_costmap_shape
from ingest.validate import FlightReport, check_image_file, validate_flight
from ingest.writer import write_labelme
from scenes.errors import ConfigError, DataFormatError
from scenes.flight import read_flight
from scenes.images import write_rgb
from tests.conftest import SAMPLE_CONFIG

H, W = SAMPLE_CONFIG.height, SAMPLE_CONFIG.width  # 270, 480
LABELLED = "f0004"  # an annotated frame of the sample flight
COSTS = CostConfig()


@pytest.fixture()
def flight(sample_flight: Path, tmp_path: Path) -> Path:
    """A private copy of the session's sample flight, free to damage."""
    return Path(shutil.copytree(sample_flight, tmp_path / "flight"))


def _validate(root: Path, **kw: Any) -> FlightReport:
    args: dict[str, Any] = {"class_names": COSTS.classes, "label_mapping": COSTS.label_mapping,
                            "unknown_labels": COSTS.unknown_labels}
    return validate_flight(read_flight(root), **{**args, **kw})


def _edit_json(path: Path, fn: Callable[[Any], None]) -> None:
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


# ---------------------------------------------------------------- faults (table)


def _truncate(root: Path) -> None:
    p = root / "frames" / "f0005.jpg"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _zero_bytes(root: Path) -> None:
    (root / "frames" / "f0006.jpg").write_bytes(b"")


def _resize(root: Path) -> None:
    write_rgb(root / "frames" / "f0007.jpg", np.full((200, 300, 3), 90, dtype=np.uint8))


def _camera(root: Path) -> None:
    _edit_json(root / "flight.json", lambda d: d["camera"].update(width=640))


def _shift_points(pts: list[list[float]], dx: float) -> list[list[float]]:
    return [[x + dx, y] for x, y in pts]


def _guide_outside(root: Path) -> None:
    def move(doc: Any) -> None:
        g = doc["frames"]["f0000"][0]
        g["waypoints"] = _shift_points(g["waypoints"], 1000.0)
        g["start"], g["target"] = g["waypoints"][0], g["waypoints"][-1]

    _edit_json(root / "pathguides.json", move)


def _polygon_outside(root: Path) -> None:
    def move(doc: Any) -> None:
        doc["shapes"][0]["points"] = _shift_points(doc["shapes"][0]["points"], -2000.0)

    _edit_json(root / "labels" / f"{LABELLED}.json", move)


def _unknown_label(root: Path) -> None:
    _edit_json(root / "labels" / f"{LABELLED}.json",
               lambda d: d["shapes"][2].update(label="tree_stump"))


def _wrong_label_size(root: Path) -> None:
    _edit_json(root / "labels" / f"{LABELLED}.json",
               lambda d: d.update(imageData=None, imagePath="", imageWidth=960, imageHeight=540))


FAULTS = [
    pytest.param(_truncate, "f0005.jpg", ["truncated JPEG", "FF D9"], id="truncated-jpeg"),
    pytest.param(_zero_bytes, "f0006.jpg", ["0 bytes"], id="zero-byte-frame"),
    pytest.param(_resize, "f0007.jpg", ["'f0007'", "300x200", f"{W}x{H}"], id="frame-size"),
    pytest.param(_camera, "flight.json", ["camera.width is 640", f"{W}x{H}"], id="camera-size"),
    pytest.param(_guide_outside, "pathguides.json", ["'f0000'", "index 1", "entirely outside",
                                                     f"{W}x{H}"], id="pathguide-outside"),
    pytest.param(_polygon_outside, f"{LABELLED}.json", ["shape 0", "'water'", "entirely outside"],
                 id="polygon-outside"),
    pytest.param(_unknown_label, f"{LABELLED}.json",
                 ["shape 2", "'tree_stump'", "costs.label_mapping",
                  "label_mapping: {tree_stump: tree}", "costs.unknown_labels: ignore"],
                 id="unknown-label"),
    pytest.param(_wrong_label_size, f"{LABELLED}.json", ["960x540", f"{W}x{H}"],
                 id="label-image-size"),
]


@pytest.mark.parametrize(("damage", "file", "values"), FAULTS)
def test_fault_gives_one_line(flight: Path, damage: Callable[[Path], None], file: str,
                              values: list[str]) -> None:
    damage(flight)
    with pytest.raises(DataFormatError) as info:
        _validate(flight)
    text = str(info.value)
    assert "\n" not in text
    assert file in text and Path(str(info.value.path)).name == file
    for value in values:
        assert value in text
    assert info.value.fix  # every error says how to fix it
    assert "mapping=" not in text and "unknown=" not in text  # config keys, not kwargs


# ---------------------------------------------------------------- what passes


def test_sample_flight_validates_clean(sample_flight: Path) -> None:
    report = _validate(sample_flight, progress=True)
    assert report == FlightReport(n_frames=SAMPLE_CONFIG.n_frames, frame_size=(H, W),
                                  n_labels=len(list((sample_flight / "labels").glob("*.json"))),
                                  n_pathguides=report.n_pathguides, notes=())
    assert report.n_pathguides > 0 and report.n_labels > 0


def test_without_class_names_labels_are_not_checked(flight: Path) -> None:
    _unknown_label(flight)
    assert validate_flight(read_flight(flight)).n_labels > 0


def test_unknown_labels_ignore_is_a_note(flight: Path) -> None:
    _unknown_label(flight)
    report = _validate(flight, unknown_labels="ignore")
    assert len(report.notes) == 1 and "'tree_stump' (1)" in report.notes[0]


def test_label_mapping_renames_and_drops(flight: Path) -> None:
    _unknown_label(flight)
    assert _validate(flight, label_mapping={"tree_stump": "rock", "ugv": None}).notes == ()
    assert _validate(flight, label_mapping={"tree_stump": None, "ugv": None}).notes == ()
    with pytest.raises(DataFormatError, match=r"'bush' \(mapped from 'tree_stump'\)"):
        _validate(flight, label_mapping={"tree_stump": "bush", "ugv": None})


def test_partially_outside_guide_and_polygon_are_fine(flight: Path) -> None:
    def half_out(doc: Any) -> None:
        g = doc["frames"]["f0000"][0]
        xs = [x for x, _ in g["waypoints"]]
        g["waypoints"] = _shift_points(g["waypoints"], -(min(xs) + max(xs)) / 2)  # straddle x=0
        g["start"], g["target"] = g["waypoints"][0], g["waypoints"][-1]

    _edit_json(flight / "pathguides.json", half_out)
    _edit_json(flight / "labels" / f"{LABELLED}.json", lambda d: d["shapes"][0].update(
        points=[[-50.0, -50.0], [10.0, -50.0], [10.0, 10.0], [-50.0, 10.0]]))
    report = _validate(flight)
    assert report.notes and "PathGuides reach outside the image (clipped)" in report.notes[0]


def test_guide_crossing_the_image_with_both_ends_outside_is_fine(flight: Path) -> None:
    def cross(doc: Any) -> None:
        g = doc["frames"]["f0000"][0]
        g["waypoints"] = [[-20.0, 100.0], [W + 20.0, 120.0]]
        g["start"], g["target"] = g["waypoints"][0], g["waypoints"][-1]

    _edit_json(flight / "pathguides.json", cross)
    assert _validate(flight).n_pathguides > 0


_MASK = np.ones((4, 6), dtype=bool)


@pytest.mark.parametrize(("shape", "outside"), [
    ({"shape_type": "polygon", "points": [[-30, -30], [-10, -30], [-10, -1]]}, True),
    ({"shape_type": "polygon", "points": [[-30, 5], [5, -30], [-30, -30]]}, True),  # bbox overlaps
    ({"shape_type": "polygon", "points": [[-30, 40], [40, -30], [-30, -30]]}, False),
    ({"shape_type": "polygon", "points": [[-30, -30], [W + 30, -30], [W + 30, H + 30],
                                          [-30, H + 30]]}, False),  # covers the whole frame
    ({"shape_type": "rectangle", "points": [[W + 1, 0], [W + 40, 40]]}, True),
    ({"shape_type": "rectangle", "points": [[W - 1, 0], [W + 40, 40]]}, False),
    ({"shape_type": "circle", "points": [[-20, 50], [-12, 50]]}, True),
    ({"shape_type": "circle", "points": [[-20, 50], [0, 50]]}, False),
    ({"shape_type": "point", "points": [[W + 3, 10]]}, True),
    ({"shape_type": "point", "points": [[W - 1, 10]]}, False),
    ({"shape_type": "points", "points": [[-5, 10], [-3, H + 4]]}, True),
    ({"shape_type": "line", "points": [[-10, H + 5], [W + 10, H + 5]]}, True),
    ({"shape_type": "line", "points": [[-10, -10], [W + 10, H + 10]]}, False),  # crosses
    ({"shape_type": "linestrip", "points": [[-10, 5], [-5, 50], [-10, 90]]}, True),
    ({"shape_type": "mask", "points": [[-6, 10], [0, 14]], "mask": _MASK}, True),
    ({"shape_type": "mask", "points": [[-5, 10], [1, 14]], "mask": _MASK}, False),
])
def test_shape_types_entirely_outside(flight: Path, shape: dict[str, Any], outside: bool) -> None:
    label = flight / "labels" / f"{LABELLED}.json"
    write_labelme(label, [{"label": "rock", **shape}], f"../frames/{LABELLED}.jpg", H, W)
    if outside:
        with pytest.raises(DataFormatError, match=r"shape 0: label 'rock' .*entirely outside"):
            _validate(flight)
    else:
        _validate(flight)


# ---------------------------------------------------------------- check_image_file


def _png_cv2(p: Path, img: np.ndarray) -> None:
    cv2.imwrite(str(p), img)


def _jpg_pil(p: Path, img: np.ndarray) -> None:
    Image.fromarray(img).save(p, "JPEG", quality=90)


def _png_pil(p: Path, img: np.ndarray) -> None:
    Image.fromarray(img).save(p, "PNG")


def _jpg_cv2(p: Path, img: np.ndarray) -> None:
    cv2.imwrite(str(p), img)


def _bmp_cv2(p: Path, img: np.ndarray) -> None:
    cv2.imwrite(str(p), img)


@pytest.mark.parametrize(("name", "write"), [
    ("a.jpg", _jpg_cv2), ("a.jpg", _jpg_pil), ("a.png", _png_cv2), ("a.png", _png_pil),
    ("a.bmp", _bmp_cv2), ("png-named.jpg", _png_pil),
])
def test_check_image_file_accepts_valid_images(tmp_path: Path, name: str,
                                               write: Callable[[Path, np.ndarray], None]) -> None:
    img = np.random.default_rng(0).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    p = tmp_path / name
    write(p, img)
    assert check_image_file(p) == (37, 53)


@pytest.mark.parametrize("suffix", [b"\x00" * 16, b" \r\n", b"VENDORTRAILER" * 20,
                                    b"\x00" * 10_000])
def test_check_image_file_is_lenient_after_the_end_marker(tmp_path: Path, suffix: bytes) -> None:
    p = tmp_path / "a.jpg"
    write_rgb(p, np.full((20, 30, 3), 128, dtype=np.uint8))
    p.write_bytes(p.read_bytes() + suffix)
    assert check_image_file(p) == (20, 30)


@pytest.mark.parametrize(("suffix", "cut", "match"), [
    (".png", 0.5, "truncated PNG .*IEND"),
    (".png", -12, "truncated PNG"),   # exactly the IEND chunk missing
    (".jpg", -2, "truncated JPEG"),   # exactly the EOI marker missing
    (".jpg", 0.01, "JPEG"),           # cut inside the header
    (".png", 0.0, "0 bytes"),
])
def test_check_image_file_refuses_truncated(tmp_path: Path, suffix: str, cut: float,
                                            match: str) -> None:
    p = tmp_path / f"a{suffix}"
    write_rgb(p, np.random.default_rng(1).integers(0, 255, (40, 60, 3), dtype=np.uint8))
    data = p.read_bytes()
    p.write_bytes(data[:int(cut)] if cut < 0 else data[:int(len(data) * cut)])
    with pytest.raises(DataFormatError, match=match) as info:
        check_image_file(p)
    assert "\n" not in str(info.value) and str(p) in str(info.value)


def test_check_image_file_refuses_garbage(tmp_path: Path) -> None:
    p = tmp_path / "a.tif"
    p.write_bytes(b"not an image at all" * 10)
    with pytest.raises(DataFormatError, match="cannot decode image"):
        check_image_file(p)


# ---------------------------------------------------------------- check_costmap_shape


def test_check_costmap_shape(tmp_path: Path) -> None:
    check_costmap_shape(tmp_path / "c.npy", (H, W), (H, W))
    check_costmap_shape(tmp_path / "c.npy", (H, W, 9), (H, W))
    with pytest.raises(DataFormatError) as info:
        check_costmap_shape(tmp_path / "c.npy", (540, 960), (H, W))
    text = str(info.value)
    assert "\n" not in text and "c.npy" in text and "960x540" in text and f"{W}x{H}" in text
    assert "udav costmap" in text


def test_bad_unknown_labels_value_is_a_config_error(sample_flight: Path) -> None:
    with pytest.raises(ConfigError, match="costs.unknown_labels"):
        _validate(sample_flight, unknown_labels="skip")
