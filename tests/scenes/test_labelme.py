"""LabelMe reader / rasteriser / writer: every shape type against hand-made masks.

Images are 20 x 30 (H x W). Expected masks are written out by hand (index ranges) or by
the closed-form rule the module documents (pixel centre within a radius / band), so
they are exact; the only tolerance is for polygons with non-lattice edges, where
OpenCV's boundary-inclusive fill adds to "centre inside the closed polygon" pixels whose
centre is within 1 px of the boundary.
"""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from costmaps.rasterize import rasterize, shape_to_mask
from ingest.writer import write_labelme
from scenes.classes import ClassMap
from scenes.errors import DataFormatError, MissingFileError
from scenes.labelme import SHAPE_TYPES, Shape, read_labelme, shapes_of_label

H, W = 20, 30
CLASSES = ("background", "water", "rock", "tree")


def _doc(shapes: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {"version": "5.5.0", "flags": {}, "shapes": shapes,
                           "imagePath": "frame.png", "imageData": None,
                           "imageHeight": H, "imageWidth": W}
    doc.update(extra)
    return doc


def _shape(label: str, points: list[list[float]], shape_type: str | None = "polygon",
           **extra: Any) -> dict[str, Any]:
    s: dict[str, Any] = {"label": label, "points": points, "group_id": None,
                         "description": "", "flags": {}, "mask": None}
    if shape_type is not None:
        s["shape_type"] = shape_type
    s.update(extra)
    return s


def _write(tmp_path: Path, doc: dict[str, Any] | str, name: str = "frame.json") -> Path:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return path


def _mask_of(tmp_path: Path, shape: dict[str, Any], **kw: Any) -> np.ndarray:
    return rasterize(_write(tmp_path, _doc([shape])), CLASSES, **kw)


def _png_b64(arr: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, "PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _grid() -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:H, 0:W]
    return xs.astype(float), ys.astype(float)


def _box(r0: int, r1: int, c0: int, c1: int, value: int = 1) -> np.ndarray:
    m = np.zeros((H, W), np.uint8)
    m[r0:r1 + 1, c0:c1 + 1] = value
    return m


# ------------------------------------------------------------------ each shape type


@pytest.mark.parametrize("shape_type", ["polygon", None])  # None: old files, no shape_type
def test_polygon_axis_aligned_exact(tmp_path: Path, shape_type: str | None) -> None:
    shape = _shape("water", [[2, 3], [7, 3], [7, 9], [2, 9]], shape_type)
    np.testing.assert_array_equal(_mask_of(tmp_path, shape), _box(3, 9, 2, 7, 1))


def test_polygon_triangle_matches_closed_polygon_within_one_px(tmp_path: Path) -> None:
    pts = [[1.3, 1.7], [27.6, 4.2], [9.1, 18.4]]
    got = _mask_of(tmp_path, _shape("rock", pts)) == 2
    poly = shapely.Polygon(pts)
    xs, ys = _grid()
    exact = shapely.intersects_xy(poly, xs, ys)
    # documented tolerance: misses only within 0.5 px of the boundary, extras within 1.5 px
    missed, extra = exact & ~got, got & ~exact
    assert np.all(shapely.distance(poly.exterior, shapely.points(xs[missed], ys[missed])) <= 0.5)
    assert np.all(shapely.distance(poly.exterior, shapely.points(xs[extra], ys[extra])) <= 1.5)
    assert missed.sum() + extra.sum() <= poly.length  # about one pixel per unit of perimeter


@pytest.mark.parametrize("points", [
    [[2, 3], [7, 9]],
    [[7, 9], [2, 3]],                    # corners in any order
    [[7, 3], [2, 9]],
    [[2, 3], [7, 3], [7, 9], [2, 9]],    # 4-point rectangles some exporters write
])
def test_rectangle(tmp_path: Path, points: list[list[float]]) -> None:
    np.testing.assert_array_equal(_mask_of(tmp_path, _shape("tree", points, "rectangle")),
                                  _box(3, 9, 2, 7, 3))


def test_oriented_rectangle_diamond(tmp_path: Path) -> None:
    pts = [[10, 2], [14, 6], [10, 10], [6, 6]]
    xs, ys = _grid()
    expected = (np.abs(xs - 10) + np.abs(ys - 6) <= 4).astype(np.uint8)
    np.testing.assert_array_equal(_mask_of(tmp_path, _shape("water", pts, "oriented_rectangle")),
                                  expected)


def test_circle_centre_and_circumference_point(tmp_path: Path) -> None:
    got = _mask_of(tmp_path, _shape("water", [[15, 10], [18, 10]], "circle"))
    xs, ys = _grid()
    expected = ((xs - 15) ** 2 + (ys - 10) ** 2 <= 9).astype(np.uint8)
    np.testing.assert_array_equal(got, expected)
    assert got.sum() == 29  # lattice points in a radius-3 disc


def test_line_width(tmp_path: Path) -> None:
    got = _mask_of(tmp_path, _shape("rock", [[2, 5], [20, 5]], "line"), line_width_px=3)
    # half width 1.5: rows 4..6; round caps reach cols 1 and 21 on all three rows
    np.testing.assert_array_equal(got, _box(4, 6, 1, 21, 2))


def test_linestrip_one_px(tmp_path: Path) -> None:
    got = _mask_of(tmp_path, _shape("rock", [[2, 2], [10, 2], [10, 12]], "linestrip"),
                   line_width_px=1)
    expected = np.maximum(_box(2, 2, 2, 10, 2), _box(2, 12, 10, 10, 2))
    np.testing.assert_array_equal(got, expected)


def test_point_and_points_discs(tmp_path: Path) -> None:
    xs, ys = _grid()
    got = _mask_of(tmp_path, _shape("tree", [[5, 5]], "point"), point_radius_px=2)
    np.testing.assert_array_equal(got, 3 * ((xs - 5) ** 2 + (ys - 5) ** 2 <= 4))
    assert (got > 0).sum() == 13
    got = _mask_of(tmp_path, _shape("tree", [[5, 5], [20, 12]], "points"), point_radius_px=1)
    expected = ((xs - 5) ** 2 + (ys - 5) ** 2 <= 1) | ((xs - 20) ** 2 + (ys - 12) ** 2 <= 1)
    np.testing.assert_array_equal(got, 3 * expected)


def test_defaults_are_labelme_line_width_10_point_radius_5(tmp_path: Path) -> None:
    xs, ys = _grid()
    got = _mask_of(tmp_path, _shape("tree", [[14, 10]], "point"))
    np.testing.assert_array_equal(got > 0, (xs - 14) ** 2 + (ys - 10) ** 2 <= 25)
    assert (got > 0).sum() == 81
    got = _mask_of(tmp_path, _shape("tree", [[0, 10], [29, 10]], "line"))
    np.testing.assert_array_equal(got > 0, _box(5, 15, 0, W - 1) > 0)


def test_mask_patch_placed_at_first_point(tmp_path: Path) -> None:
    patch = np.array([[1, 0, 0, 1], [0, 1, 1, 0], [1, 1, 1, 1]], np.uint8)
    shape = _shape("water", [[4, 6], [7, 8]], "mask", mask=_png_b64(patch))
    got = _mask_of(tmp_path, shape)
    expected = np.zeros((H, W), np.uint8)
    expected[6:9, 4:8] = patch
    np.testing.assert_array_equal(got, expected)


def test_mask_patch_clipped_at_image_border(tmp_path: Path) -> None:
    patch = np.ones((4, 5), np.uint8) * 255
    shape = _shape("water", [[27, -2], [31, 1]], "mask", mask=_png_b64(patch))
    np.testing.assert_array_equal(_mask_of(tmp_path, shape), _box(0, 1, 27, 29, 1))


def test_shape_outside_image_marks_nothing(tmp_path: Path) -> None:
    assert _mask_of(tmp_path, _shape("water", [[40, 40], [50, 40], [45, 50]])).sum() == 0
    assert _mask_of(tmp_path, _shape("water", [[-20, 5], [-10, 5]], "line")).sum() == 0


def test_every_shape_type_is_covered() -> None:
    tested = {"polygon", "rectangle", "oriented_rectangle", "circle", "line", "linestrip",
              "point", "points", "mask"}
    assert tested == set(SHAPE_TYPES)


# ------------------------------------------------------------- order and repair


def test_later_shapes_paint_over_earlier(tmp_path: Path) -> None:
    a = _shape("water", [[2, 2], [12, 12]], "rectangle")
    b = _shape("tree", [[8, 8], [20, 15]], "rectangle")
    ab = rasterize(_write(tmp_path, _doc([a, b]), "ab.json"), CLASSES)
    ba = rasterize(_write(tmp_path, _doc([b, a]), "ba.json"), CLASSES)
    assert np.all(ab[8:13, 8:13] == 3) and np.all(ba[8:13, 8:13] == 1)
    assert ab[2, 2] == ba[2, 2] == 1 and ab[15, 20] == ba[15, 20] == 3
    assert ab[0, 0] == 0


def test_self_intersecting_bow_tie_is_two_triangles(tmp_path: Path) -> None:
    pts = [[2, 2], [12, 12], [12, 2], [2, 12]]
    got = _mask_of(tmp_path, _shape("rock", pts))
    xs, ys = _grid()
    expected = (xs >= 2) & (xs <= 12) & (np.abs(ys - 7) <= np.abs(xs - 7))
    np.testing.assert_array_equal(got > 0, expected)
    assert got[3, 7] == 0 and got[7, 7] == 2  # the pinch: only the crossing pixel


def test_self_crossing_loop_leaves_no_hole(tmp_path: Path) -> None:
    # the ring crosses itself; make_valid(method="structure") keeps the union
    pts = [[3, 3], [13, 3], [13, 13], [3, 13], [3, 5], [8, 5], [8, 8], [0, 8], [0, 3]]
    got = _mask_of(tmp_path, _shape("rock", pts))
    assert np.all(got[3:14, 3:14] == 2)     # the square, including the crossed region
    assert np.all(got[3:9, 0:3] == 2)       # the flap outside it
    assert got[10, 1] == 0 and got[14, 5] == 0


def test_collinear_polygon_marks_its_outline(tmp_path: Path) -> None:
    got = _mask_of(tmp_path, _shape("rock", [[2, 4], [8, 4], [14, 4]]))
    np.testing.assert_array_equal(got, _box(4, 4, 2, 14, 2))


# ------------------------------------------------------------------ images


def _frame_png(path: Path, h: int = H, w: int = W) -> np.ndarray:
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)
    return rgb


def test_embedded_image_data_and_image_path_give_same_image(tmp_path: Path) -> None:
    root = tmp_path / "flight"
    rgb = _frame_png(root / "frames" / "f1.png")
    (root / "labels").mkdir()
    by_path = _write(root / "labels", _doc([], imagePath="../frames/f1.png"), "a.json")
    b64 = base64.b64encode((root / "frames" / "f1.png").read_bytes()).decode()
    embedded = _write(root / "labels", _doc([], imagePath="missing.png", imageData=b64), "b.json")
    windows = _write(root / "labels", _doc([], imagePath="..\\frames\\f1.png"), "c.json")
    for p in (by_path, embedded, windows):
        doc = read_labelme(p, root=root)
        np.testing.assert_array_equal(doc.load_image(), rgb)
    assert read_labelme(by_path, root=root).image_path == (root / "frames" / "f1.png").resolve()


@pytest.mark.parametrize("image_path", ["../../outside.png", "../../flight2/f.png", "ABS"])
def test_image_path_escaping_root_refused(tmp_path: Path, image_path: str) -> None:
    root = tmp_path / "flight"
    (root / "labels").mkdir(parents=True)
    outside = tmp_path / "outside.png"
    _frame_png(outside)
    if image_path == "ABS":
        image_path = str(outside)
    path = _write(root / "labels", _doc([], imagePath=image_path))
    with pytest.raises(DataFormatError, match="outside the dataset root") as err:
        read_labelme(path, root=root)
    assert str(path) in str(err.value)
    with pytest.raises(DataFormatError, match="outside the dataset root"):
        rasterize(path, CLASSES, root=root)
    # with the image embedded the path is never opened, so it is not refused
    b64 = base64.b64encode(outside.read_bytes()).decode()
    embedded = _write(root / "labels", _doc([], imagePath=image_path, imageData=b64), "e.json")
    assert read_labelme(embedded, root=root).load_image().shape == (H, W, 3)


def test_missing_image(tmp_path: Path) -> None:
    path = _write(tmp_path, _doc([_shape("water", [[2, 3], [7, 9]], "rectangle")],
                                 imagePath="nowhere.png"))
    doc = read_labelme(path)           # masks need no image
    assert rasterize(doc, CLASSES).sum() > 0
    with pytest.raises(MissingFileError, match="nowhere.png"):
        doc.load_image()
    no_size = _doc([], imagePath="nowhere.png")
    del no_size["imageHeight"]
    with pytest.raises(DataFormatError, match="imageHeight"):
        read_labelme(_write(tmp_path, no_size, "nosize.json"))


def test_corrupt_image_one_clear_error(tmp_path: Path) -> None:
    _frame_png(tmp_path / "frame.png")
    data = (tmp_path / "frame.png").read_bytes()
    (tmp_path / "frame.png").write_bytes(data[: len(data) // 2])  # truncated pixel data
    doc = read_labelme(_write(tmp_path, _doc([])))  # the header still reads
    with pytest.raises(DataFormatError, match="cannot decode the image"):
        doc.load_image()
    (tmp_path / "frame.png").write_bytes(b"not an image at all")
    with pytest.raises(DataFormatError, match="cannot decode"):
        read_labelme(tmp_path / "frame.json")


def test_size_taken_from_image_when_keys_missing(tmp_path: Path) -> None:
    _frame_png(tmp_path / "frame.png", 12, 17)
    raw = _doc([])
    del raw["imageHeight"], raw["imageWidth"]
    doc = read_labelme(_write(tmp_path, raw))
    assert (doc.image_height, doc.image_width) == (12, 17)


def test_image_size_mismatch(tmp_path: Path) -> None:
    _frame_png(tmp_path / "frame.png", 25, 30)
    path = _write(tmp_path, _doc([]))
    with pytest.raises(DataFormatError, match=r"30x25 .* 30x20") as err:
        read_labelme(path)
    assert str(path) in str(err.value)
    doc = read_labelme(path, check_image=False)
    with pytest.raises(DataFormatError, match="imageHeight"):
        doc.load_image()


# ------------------------------------------------------------------ bad input


def test_malformed_json(tmp_path: Path) -> None:
    path = _write(tmp_path, '{"shapes": [\n  {"label": "water",,}\n]}')
    with pytest.raises(DataFormatError, match="malformed JSON") as err:
        read_labelme(path)
    assert f"{path}:2:" in str(err.value)


@pytest.mark.parametrize(("doc", "match"), [
    ([], "expected a JSON object"),
    ({"imageHeight": 20, "imageWidth": 30}, "missing key 'shapes'"),
    (_doc([{"label": "water"}]), "shape 0: missing key 'points'"),
    (_doc([_shape("water", [[1, 1], [5, 5]], "rectangle"), {"points": [[1, 1]]}]), "shape 1: missing key 'label'"),
    (_doc([_shape("water", [[1, 1], [2, 2], [3, 3]], "circle")]), "shape 0: .*'circle' needs 2 points, got 3"),
    (_doc([_shape("water", [[1, 1], [2, 2]])]), "'polygon' needs at least 3 points"),
    (_doc([_shape("water", [[1, 1], [2, 2], [3, 3]], "rectangle")]), "'rectangle' needs 2 .or 4. points"),
    (_doc([_shape("water", [[1, 1]], "line")]), "'line' needs 2 points"),
    (_doc([_shape("water", [[1, 1], [2, 2]], "point")]), "'point' needs 1 points"),
    (_doc([_shape("water", [[1, 1], [2, 2]], "oriented_rectangle")]), "needs 4 points"),
    (_doc([_shape("water", [[1, 1], [2, 2]], "mask")]), "needs a base64 PNG"),
    (_doc([_shape("water", [[1, 1], [2, 2]], "mask", mask="!!notpng")]), "cannot decode the mask"),
    (_doc([_shape("water", [[1, 1], [2, 2]], "ellipse")]), "unknown shape_type 'ellipse'"),
    (_doc([_shape("water", [[1, "a"], [2, 2], [3, 3]])]), "points must be a list"),
    (_doc([_shape("water", [[1, 2, 3], [2, 2], [3, 3]])]), "points must be a list"),
    (_doc([_shape(7, [[1, 1], [2, 2], [3, 3]])]), "label must be a string"),  # type: ignore[arg-type]
    (_doc([_shape("water", [[1, 1], [2, 2], [3, 3]], group_id="a")]), "group_id"),
    (_doc([], imageHeight=-3), "imageHeight"),
    (_doc([], imageWidth="wide"), "imageWidth"),
    (_doc([], imageWidth=12.5), "imageWidth"),
    (_doc([], imageHeight=1e400), "imageHeight"),
    (_doc([], imageHeight=float("nan")), "imageHeight"),
    (_doc([], imageData=17), "imageData"),
])
def test_bad_content_one_clear_error(tmp_path: Path, doc: Any, match: str) -> None:
    path = _write(tmp_path, doc)
    with pytest.raises(DataFormatError, match=match) as err:
        rasterize(path, CLASSES)
    assert str(path) in str(err.value)


def test_nan_point_rejected(tmp_path: Path) -> None:
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(_doc([_shape("water", [[1, float("nan")], [2, 2], [3, 3]])])))
    with pytest.raises(DataFormatError, match="shape 0: .*NaN"):
        read_labelme(path)


# ------------------------------------------------------------------ labels


def test_unknown_label_error_names_file_label_and_classes(tmp_path: Path) -> None:
    path = _write(tmp_path, _doc([_shape("water", [[1, 1], [5, 5]], "rectangle"),
                                  _shape("stone", [[8, 8], [12, 12]], "rectangle")]))
    with pytest.raises(DataFormatError) as err:
        rasterize(path, CLASSES)
    text = str(err.value)
    assert str(path) in text and "shape 1" in text and "'stone'" in text
    assert all(c in text for c in CLASSES) and "mapping" in text


def test_unknown_label_ignore_and_mapping(tmp_path: Path) -> None:
    path = _write(tmp_path, _doc([_shape("water", [[1, 1], [5, 5]], "rectangle"),
                                  _shape("stone", [[3, 3], [12, 12]], "rectangle"),
                                  _shape("ugv", [[20, 10]], "point")]))
    ignored = rasterize(path, CLASSES, unknown="ignore")
    np.testing.assert_array_equal(ignored, _box(1, 5, 1, 5, 1))
    mapped = rasterize(path, CLASSES, mapping={"stone": "rock", "ugv": None})
    expected = _box(1, 5, 1, 5, 1)
    expected[3:13, 3:13] = 2
    np.testing.assert_array_equal(mapped, expected)
    with pytest.raises(DataFormatError, match="'ugv'"):
        rasterize(path, CLASSES, mapping={"stone": "rock"})
    with pytest.raises(DataFormatError, match="'gravel' .mapped from 'stone'."):
        rasterize(path, CLASSES, mapping={"stone": "gravel", "ugv": None})


def test_class_map_accepted_and_ids_follow_order(tmp_path: Path) -> None:
    path = _write(tmp_path, _doc([_shape("tree", [[1, 1], [5, 5]], "rectangle"),
                                  _shape("water", [[10, 1], [15, 5]], "rectangle")]))
    mask = rasterize(path, ClassMap.paper())
    assert mask.dtype == np.uint8 and mask.shape == (H, W)
    assert mask[1, 1] == ClassMap.paper().names.index("tree") and mask[1, 10] == 1


def test_shapes_of_label_reads_ugv_point(tmp_path: Path) -> None:
    path = _write(tmp_path, _doc([_shape("water", [[1, 1], [5, 5]], "rectangle"),
                                  _shape("ugv", [[20.5, 10.25]], "point", group_id=3)]))
    (ugv,) = shapes_of_label(read_labelme(path), "ugv")
    np.testing.assert_array_equal(ugv.points, [[20.5, 10.25]])
    assert ugv.group_id == 3 and ugv.points.dtype == np.float64
    assert not ugv.points.flags.writeable
    assert shapes_of_label(read_labelme(path), "tree") == ()


# ------------------------------------------------------------------ writer


def test_write_read_round_trip_every_type(tmp_path: Path) -> None:
    patch = np.zeros((3, 4), bool)
    patch[1, 1:3] = True
    shapes = [
        Shape("water", "polygon", np.array([[1, 1], [8, 1.5], [4, 9]])),
        Shape("rock", "rectangle", np.array([[10, 1], [14, 6]]), group_id=2),
        Shape("tree", "oriented_rectangle", np.array([[20, 2], [24, 6], [20, 10], [16, 6]])),
        Shape("water", "circle", np.array([[5, 15], [7, 15]]), flags={"occluded": True}),
        Shape("rock", "line", np.array([[0, 19], [29, 19]])),
        Shape("rock", "linestrip", np.array([[25, 12], [28, 12], [28, 18]])),
        Shape("tree", "point", np.array([[12.5, 14.5]])),
        Shape("tree", "points", np.array([[15, 17], [18, 17]])),
        Shape("water", "mask", np.array([[20, 14], [23, 16]]), mask=patch),
    ]
    assert {s.shape_type for s in shapes} == set(SHAPE_TYPES)
    path = write_labelme(tmp_path / "labels" / "f.json", shapes, "../frames/f.png", H, W)
    raw = json.loads(path.read_text())
    assert set(raw) >= {"version", "flags", "shapes", "imagePath", "imageData",
                        "imageHeight", "imageWidth"}
    assert raw["version"].startswith("5.") and raw["imageData"] is None
    assert raw["imagePath"] == "../frames/f.png"
    doc = read_labelme(path)
    assert len(doc.shapes) == len(shapes)
    for a, b in zip(shapes, doc.shapes, strict=True):
        assert (a.label, a.shape_type, a.group_id, a.flags) == (b.label, b.shape_type,
                                                                b.group_id, b.flags)
        np.testing.assert_array_equal(a.points, b.points)
        if a.mask is not None:
            assert b.mask is not None
            np.testing.assert_array_equal(a.mask, b.mask)
    expected = np.zeros((H, W), np.uint8)
    for s in shapes:
        expected[shape_to_mask(s, H, W, line_width_px=2)] = CLASSES.index(s.label)
    np.testing.assert_array_equal(rasterize(path, CLASSES, line_width_px=2), expected)


def test_writer_accepts_mappings_and_absolute_image_path(tmp_path: Path) -> None:
    img = tmp_path / "frames" / "f.png"
    path = write_labelme(tmp_path / "labels" / "f.json",
                         [{"label": "rock", "points": [[1, 1], [4, 1], [2, 5]]}], img, H, W)
    assert json.loads(path.read_text())["imagePath"] == "../frames/f.png"
    assert read_labelme(path).shapes[0].shape_type == "polygon"
    with pytest.raises(DataFormatError, match="shape 0"):
        write_labelme(tmp_path / "bad.json", [{"label": "rock", "points": [[1, 1]],
                                               "shape_type": "circle"}], "f.png", H, W)
    for bad_h in (0, 12.5, "tall"):
        with pytest.raises(DataFormatError, match="height must be an integer"):
            write_labelme(tmp_path / "bad.json", [], "f.png", bad_h, W)  # type: ignore[arg-type]
    assert not (tmp_path / "bad.json").exists()


# ------------------------------------------------------------------ hypothesis

_coord = st.one_of(st.floats(-40, 60, allow_nan=False), st.integers(-5, 40),
                   st.sampled_from([float("nan"), float("inf"), 1e12]))
_points = st.lists(st.lists(_coord, min_size=2, max_size=2), min_size=0, max_size=7)
_raw_shape = st.fixed_dictionaries(
    {"label": st.sampled_from(["water", "rock", "tree", "stone"]), "points": _points},
    optional={"shape_type": st.sampled_from([*SHAPE_TYPES, None, "ellipse"]),
              "group_id": st.one_of(st.none(), st.integers(0, 5)),
              "mask": st.sampled_from([None, "", "AAAA", _png_b64(np.ones((2, 3), np.uint8))])},
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shapes=st.lists(_raw_shape, max_size=6), h=st.integers(1, 25), w=st.integers(1, 25),
       unknown=st.sampled_from(["error", "ignore"]))
def test_reader_never_raises_outside_data_format_error(tmp_path: Path, shapes: list[dict],
                                                       h: int, w: int, unknown: str) -> None:
    path = tmp_path / "h.json"
    path.write_text(json.dumps({"shapes": shapes, "imagePath": "x.png", "imageData": None,
                                "imageHeight": h, "imageWidth": w}))
    try:
        mask = rasterize(path, CLASSES, unknown=unknown)  # type: ignore[arg-type]
    except DataFormatError as err:
        assert str(path) in str(err)
        return
    assert mask.shape == (h, w) and mask.dtype == np.uint8
    assert mask.max(initial=0) < len(CLASSES)


# rounded to 1e-4 px (annotation precision); tiny values like 1e-261 only make shapely's
# distance underflow in the test's own check
_xy = st.tuples(st.floats(-5, 35, allow_nan=False).map(lambda v: round(v, 4)),
                st.floats(-5, 25, allow_nan=False).map(lambda v: round(v, 4)))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(pts=st.lists(_xy, min_size=3, max_size=8))
def test_random_polygons_cover_their_repaired_area(tmp_path: Path,
                                                   pts: list[tuple[float, float]]) -> None:
    """Any finite polygon (self-intersecting or not) rasterises; the mask contains every
    pixel centre more than 0.5 px inside the repaired polygon and nothing farther than
    1.5 px from it (the documented tolerance)."""
    path = _write(tmp_path, _doc([_shape("rock", [list(p) for p in pts])]), "p.json")
    got = rasterize(path, CLASSES) == 2
    repaired = shapely.make_valid(shapely.Polygon(pts), method="structure",
                                  keep_collapsed=False)
    xs, ys = _grid()
    if repaired.is_empty or repaired.area == 0:
        outline = shapely.LineString(pts + [pts[0]])
        far = shapely.distance(outline, shapely.points(xs[got], ys[got]))
        assert np.all(far <= 0.5 + 1e-9)
        return
    deep_inside = shapely.contains_xy(repaired.buffer(-0.5), xs, ys)
    assert np.all(got[deep_inside])
    far = shapely.distance(repaired, shapely.points(xs[got], ys[got]))
    assert np.all(far <= 1.5)
