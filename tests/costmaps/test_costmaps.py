"""Cost maps: class tables, clearance (monotonic), soft costs, polygons, config files, I/O."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon, box

from costmaps import (
    LETHAL_NODATA,
    ClearanceConfig,
    CostConfig,
    CostMap,
    apply_clearance,
    base_cost_from_mask,
    clearance_profile,
    cost_from_labelme,
    cost_from_mask,
    cost_from_polygons,
    cost_from_probs,
    distance_to_lethal,
    expected_cost,
    load_cost_config,
    load_costmap,
    mask_from_polygons,
    save_costmap,
)
from costmaps.batch import build_costmaps
from scenes.classes import PAPER_CLASSES
from scenes.errors import ConfigError, DataFormatError

ROCK = PAPER_CLASSES.index("rock")
WATER = PAPER_CLASSES.index("water")


#: The paper's nine classes in id order (Method, "A* Planning"), spelled out here rather than
#: imported, so the table is checked against the paper and not against itself.
PAPER_NINE = ("background", "water", "barrier", "vehicle", "person", "animal", "rock", "bench", "tree")
#: The paper's lethal classes: everything its planners must avoid (Prompt 1: "Follow open ground
#: and avoid water, barriers, large rocks, vehicles, people, animals, trees, benches"), i.e.
#: every class but background, which is the open ground A* may cross.
PAPER_LETHAL = ("water", "barrier", "vehicle", "person", "animal", "rock", "bench", "tree")


def test_default_table_is_the_papers():
    cfg = CostConfig()
    assert cfg.classes == PAPER_NINE
    costs = dict(zip(cfg.classes, cfg.class_costs(), strict=True))
    assert costs == {"background": 1.0, **{c: math.inf for c in PAPER_LETHAL}}
    assert cfg.lethal_classes() == PAPER_LETHAL
    # what the cost map makes of each class id: a one-cell mask per class
    cost = base_cost_from_mask(np.arange(9, dtype=np.uint8)[None], cfg)[0]
    assert [PAPER_NINE[i] for i in np.flatnonzero(np.isinf(cost))] == list(PAPER_LETHAL)
    assert cost[0] == 1.0


@pytest.mark.parametrize("name", PAPER_NINE)
def test_astar_never_crosses_a_lethal_class(name):
    """A wall of one class across a background field, with a gap at the bottom: A* on the
    default cost map goes through the gap for each of the paper's lethal classes (and finds
    nothing when the wall is closed), and straight across for background."""
    from baselines.astar import plan

    k = PAPER_NINE.index(name)
    mask = np.zeros((9, 15), np.uint8)
    mask[:8, 7] = k  # rows 0..7 of column 7; row 8 is the gap
    res = plan(cost_from_mask(mask, CostConfig()).cost, (0, 0), (0, 14), snap_radius=0)
    assert res.ok, res.reason
    rows, cols = res.path_rc.T
    crossed = rows[cols == 7]
    if name in PAPER_LETHAL:
        assert (crossed == 8).all() and not (mask[rows, cols] == k).any()
        mask[8, 7] = k  # closed
        closed = plan(cost_from_mask(mask, CostConfig()).cost, (0, 0), (0, 14), snap_radius=0)
        assert not closed.ok and closed.status == "unreachable"
    else:
        assert (rows == 0).all() and len(res.path_rc) == 15  # the straight line, 15 cells


def test_hand_computed_mask_costs_with_ignore_index():
    cfg = CostConfig(costs={**CostConfig().costs, "water": 7.5}, ignore_cost=3.0)
    mask = np.array([[0, WATER, ROCK], [255, 0, 0]], dtype=np.uint8)
    cost = base_cost_from_mask(mask, cfg)
    assert cost.dtype == np.float32
    np.testing.assert_array_equal(cost, np.array([[1.0, 7.5, np.inf], [3.0, 1.0, 1.0]], np.float32))
    default = base_cost_from_mask(mask, CostConfig())
    assert np.isinf(default[1, 0])  # the ignore index is lethal by default


def test_distance_to_lethal_known_values():
    lethal = np.zeros((5, 5), bool)
    lethal[2, 2] = True
    d = distance_to_lethal(lethal)
    assert d.dtype == np.float32
    assert d[2, 2] == 0 and d[2, 4] == 2 and d[0, 0] == pytest.approx(math.sqrt(8))
    assert np.isinf(distance_to_lethal(np.zeros((3, 3), bool))).all()


def test_clearance_hand_computed():
    mask = np.zeros((1, 9), np.uint8)
    mask[0, 0] = ROCK
    cfg = CostConfig(clearance=ClearanceConfig(inscribed_radius=2, inflation_radius=5,
                                               cost_scaling_factor=0.5, inflation_cost=10))
    cost = cost_from_mask(mask, cfg).cost[0]
    assert np.isinf(cost[:3]).all()  # the rock and d = 1, 2 (inscribed)
    for d in (3, 4, 5):
        assert cost[d] == pytest.approx(1 + 10 * math.exp(-0.5 * (d - 2)), rel=1e-6)
    np.testing.assert_array_equal(cost[6:], 1.0)


def test_clearance_in_metres_needs_gsd():
    mask = np.zeros((1, 12), np.uint8)
    mask[0, 0] = ROCK
    cfg = CostConfig(clearance=ClearanceConfig(inscribed_radius=0.2, inflation_radius=0.5,
                                               units="m"))
    with pytest.raises(ConfigError, match="gsd"):
        cost_from_mask(mask, cfg)
    cost = cost_from_mask(mask, cfg, gsd_m=0.1).cost[0]  # 2 px inscribed, 5 px inflation
    assert np.isinf(cost[:3]).all() and np.isfinite(cost[3]) and cost[6] == 1.0


@settings(max_examples=60, deadline=None)
@given(ins=st.floats(0, 20), infl=st.floats(0, 40), k=st.floats(0, 5), c=st.floats(0, 100))
def test_clearance_profile_monotonic_for_every_radius(ins, infl, k, c):
    d = np.linspace(0, 60, 2401)
    prof = clearance_profile(d, ins, infl, k, c)
    assert np.all(prof[1:] <= prof[:-1]), "added cost must not increase with distance"
    assert np.isinf(prof[d <= ins]).all() and np.isinf(prof[0])
    assert np.all(prof[d > max(ins, infl)] == 0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), ins=st.floats(0, 4), infl=st.floats(0, 9),
       k=st.floats(0.01, 3))
def test_inflated_grid_monotonic_in_distance(seed, ins, infl, k):
    rng = np.random.default_rng(seed)
    mask = np.where(rng.random((24, 24)) < 0.05, ROCK, 0).astype(np.uint8)
    cfg = CostConfig(clearance=ClearanceConfig(inscribed_radius=ins, inflation_radius=infl,
                                               cost_scaling_factor=k, inflation_cost=20))
    cost = cost_from_mask(mask, cfg).cost.astype(np.float64)
    d = distance_to_lethal(mask == ROCK).astype(np.float64)
    order = np.argsort(d, axis=None, kind="stable")
    dd, cc = d.ravel()[order], cost.ravel()[order]
    # Same base class everywhere off the rocks: cost is a non-increasing function of d.
    for lo in np.unique(dd):
        later = cc[dd > lo]
        if later.size:
            assert later.max() <= cc[dd == lo].min() + 1e-6


def test_expected_cost_soft_and_lethal_threshold():
    cfg = CostConfig(costs={**CostConfig().costs, "water": "lethal"}, soft_lethal_cost=50,
                     soft_lethal_threshold=0.5)
    probs = np.zeros((len(PAPER_CLASSES), 1, 3))
    probs[0] = [1.0, 0.8, 0.4]
    probs[WATER] = [0.0, 0.2, 0.6]
    exp = expected_cost(probs, cfg)
    assert exp[0, 0] == pytest.approx(1.0)
    assert exp[0, 1] == pytest.approx(0.8 * 1 + 0.2 * 50)
    assert np.isinf(exp[0, 2])
    hard = cost_from_probs(probs, cfg, soft=False).cost
    np.testing.assert_array_equal(hard, np.array([[1.0, 1.0, np.inf]], np.float32))
    with pytest.raises(DataFormatError, match="sum to 1"):
        expected_cost(probs * 0.5, cfg)
    with pytest.raises(DataFormatError, match="C=9"):
        expected_cost(probs[:3], cfg)


def test_polygons_rasterise_by_pixel_centre():
    poly = Polygon([(1.5, 0.5), (4.5, 0.5), (4.5, 2.5), (1.5, 2.5)])  # covers cols 2-4, rows 1-2
    mask = mask_from_polygons([("rock", poly), ("water", box(3.5, 1.5, 5.5, 3.5))], 5, 7)
    expected = np.zeros((5, 7), np.uint8)
    expected[1:3, 2:5] = ROCK
    expected[2:4, 4:6] = WATER  # painted later, over the rock
    np.testing.assert_array_equal(mask, expected)
    cm = cost_from_polygons([("rock", poly)], 5, 7)
    assert np.isinf(cm.cost[1:3, 2:5]).all() and cm.cost[0, 0] == 1.0
    with pytest.raises(DataFormatError, match="lava"):
        mask_from_polygons([("lava", poly)], 5, 7)


def test_labelme_to_costmap(tmp_path: Path):
    doc = {"version": "5.2.1", "flags": {}, "imagePath": None, "imageData": None,
           "imageHeight": 6, "imageWidth": 8,
           "shapes": [{"label": "rock", "points": [[1, 1], [3, 1], [3, 3], [1, 3]],
                       "shape_type": "polygon", "group_id": None, "flags": {}},
                      {"label": "ugv", "points": [[6, 4]], "shape_type": "point",
                       "group_id": None, "flags": {}}]}
    path = tmp_path / "f1.json"
    path.write_text(json.dumps(doc))
    cm = cost_from_labelme(path)
    assert cm.frame_id == "f1" and cm.shape == (6, 8)
    assert np.isinf(cm.cost[1:4, 1:4]).all()
    assert np.isfinite(cm.cost[4, 6])  # the ugv marker is dropped by the default mapping


def test_config_file_roundtrip_and_errors(tmp_path: Path):
    good = tmp_path / "costs.yaml"
    good.write_text("costs: {background: 1.0, water: 4, barrier: lethal, vehicle: .inf, person: inf,"
                    " animal: lethal, rock: lethal, bench: lethal, tree: 9}\n"
                    "clearance: {inscribed_radius: 1, inflation_radius: 3, units: px}\n")
    cfg = load_cost_config(good)
    assert cfg.class_costs()[1] == 4.0 and math.isinf(cfg.class_costs()[3])
    assert cfg.clearance.inflation_radius == 3.0
    assert cfg.table_hash() != CostConfig().table_hash()
    typo = tmp_path / "typo.yaml"
    typo.write_text("clearence: {}\n")
    with pytest.raises(ConfigError, match="did you mean 'clearance'"):
        load_cost_config(typo)
    with pytest.raises(ConfigError, match="no cost for class"):
        CostConfig(costs={"background": 1.0})
    with pytest.raises(ConfigError, match="not a cost"):
        CostConfig(costs={**CostConfig().costs, "water": "deep"})
    with pytest.raises(ConfigError):
        ClearanceConfig(inscribed_radius=-1)


def _sample_map(georef: bool) -> CostMap:
    rng = np.random.default_rng(0)
    cost = rng.uniform(1, 9, (7, 11)).astype(np.float32)
    cost[2:4, 3:6] = np.inf
    if georef:
        return CostMap(cost, 0.05, "abc123", "frame7", (0.05, 0.0, 500000.0, 0.0, -0.05, 4.1e6),
                       "EPSG:32633", {"source": "test"})
    return CostMap(cost, None, "abc123", "frame7")


@pytest.mark.parametrize("suffix", [".npy", ".tif"])
@pytest.mark.parametrize("georef", [False, True])
def test_npy_geotiff_roundtrip(tmp_path: Path, suffix: str, georef: bool):
    cm = _sample_map(georef)
    back = load_costmap(save_costmap(cm, tmp_path / f"m{suffix}"))
    np.testing.assert_array_equal(back.cost, cm.cost)
    assert np.isinf(back.cost[2:4, 3:6]).all()
    assert back.class_table_hash == "abc123" and back.frame_id == "frame7"
    assert back.gsd_m == cm.gsd_m
    if georef:
        assert back.transform == pytest.approx(cm.transform)
        assert back.crs is not None and "32633" in back.crs
    else:
        assert back.transform is None and back.crs is None


def test_geotiff_lethal_is_nodata(tmp_path: Path):
    import rasterio

    path = save_costmap(_sample_map(True), tmp_path / "m.tif")
    with rasterio.open(path) as src:
        raw = src.read(1)
        assert src.nodata == LETHAL_NODATA and src.tags()["UDAV_LETHAL"] == "nodata"
    assert (raw[2:4, 3:6] == LETHAL_NODATA).all() and np.isfinite(raw).all()


def test_png_preview(tmp_path: Path):
    import cv2

    path = save_costmap(_sample_map(False), tmp_path / "m.png")
    img = cv2.imread(str(path))
    assert img.shape == (7, 11, 3) and (img[2:4, 3:6] == 0).all()


def test_apply_clearance_without_lethal_cells_is_identity():
    base = np.full((4, 4), 2.0, np.float32)
    cfg = CostConfig(clearance=ClearanceConfig(inscribed_radius=1, inflation_radius=3))
    np.testing.assert_array_equal(apply_clearance(base, cfg), base)


def test_build_costmaps_from_masks_is_resumable(tmp_path: Path):
    import cv2

    src = tmp_path / "masks"
    src.mkdir()
    for i in range(3):
        m = np.zeros((10, 12), np.uint8)
        m[i:i + 3, 4:6] = ROCK
        cv2.imwrite(str(src / f"f{i}.png"), m)
    out = tmp_path / "out"
    first = build_costmaps(out, CostConfig(), source="masks", inputs=src, formats=["tif"],
                           progress=False)
    assert [b.skipped for b in first] == [False] * 3
    again = build_costmaps(out, CostConfig(), source="masks", inputs=src, formats=["tif"],
                           progress=False)
    assert [b.skipped for b in again] == [True] * 3
    cm = load_costmap(out / "f1.npy")
    assert np.isinf(cm.cost[1:4, 4:6]).all() and (out / "f1.tif").is_file()
    assert (out / "manifest.json").is_file()


def test_build_costmaps_from_sample_flight(sample_flight: Path, tmp_path: Path):
    built = build_costmaps(tmp_path / "cm", CostConfig(), flight=sample_flight, progress=False)
    assert built and all(not b.skipped for b in built)
    cm = load_costmap(built[0].path)
    assert cm.gsd_m is not None and cm.lethal.any() and np.isfinite(cm.cost).any()


@pytest.mark.parametrize("suffix", [".npy", ".tif"])
@pytest.mark.parametrize("cut", [0, 5, 60, -7])
def test_empty_or_truncated_costmap_is_a_data_format_error(tmp_path: Path, suffix: str, cut: int):
    path = save_costmap(_sample_map(False), tmp_path / f"m{suffix}")
    data = path.read_bytes()
    if suffix == ".tif" and cut == -7:
        cut = len(data) // 2  # the TIFF directory sits at the end: cut into the pixel data
    path.write_bytes(data[:cut])
    with pytest.raises(DataFormatError) as err:
        load_costmap(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: cost map ") and "\n" not in msg
    assert "rebuild it with `udav costmap`" in msg
    if cut == 0:
        assert "is empty (0 bytes)" in msg
    assert "allow_pickle" not in msg


def test_npz_or_text_under_npy_name_is_a_data_format_error(tmp_path: Path):
    path = tmp_path / "m.npy"
    with path.open("wb") as fh:
        np.savez(fh, cost=np.ones((3, 3)))
    with pytest.raises(DataFormatError, match=r"m\.npy: is an \.npz archive"):
        load_costmap(path)
    path.write_text("hello")
    with pytest.raises(DataFormatError, match=r"m\.npy: cost map has no NumPy \.npy header"):
        load_costmap(path)


@pytest.mark.parametrize("bad", [float("nan"), -2.0, -math.inf])
def test_costmap_file_with_nan_or_negative_names_the_file_and_cell(tmp_path: Path, bad: float):
    cost = np.ones((4, 6), np.float32)
    cost[2, 5] = bad
    cost[3, 0] = bad
    path = tmp_path / "m.npy"
    np.save(path, cost)
    what = "NaN" if math.isnan(bad) else "a negative value"
    with pytest.raises(DataFormatError) as err:
        load_costmap(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: cost map has {what}") and "(row 2, col 5)" in msg
    assert "2 such cell(s)" in msg and "rebuild it with `udav costmap`" in msg


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_geotiff_with_nan_nodata_or_nan_cells(tmp_path: Path):
    import rasterio

    cost = np.ones((3, 4), np.float32)
    cost[1, 2] = np.nan
    for nodata, ok in ((float("nan"), True), (None, False)):
        path = tmp_path / f"m{nodata}.tif"
        with rasterio.open(path, "w", driver="GTiff", height=3, width=4, count=1, dtype="float32",
                           nodata=nodata) as dst:
            dst.write(cost, 1)
        if ok:  # NaN is the nodata value: lethal
            assert np.isinf(load_costmap(path).cost[1, 2])
        else:
            with pytest.raises(DataFormatError, match=rf"{path.name}: cost map has NaN at \(row 1, col 2\)"):
                load_costmap(path)


def _labelme(tmp_path: Path, label: str) -> Path:
    doc = {"version": "5.2.1", "flags": {}, "imagePath": None, "imageData": None,
           "imageHeight": 6, "imageWidth": 8,
           "shapes": [{"label": "rock", "points": [[1, 1], [3, 1], [3, 3], [1, 3]],
                       "shape_type": "polygon", "group_id": None, "flags": {}},
                      {"label": label, "points": [[5, 1], [7, 1], [7, 3], [5, 3]],
                       "shape_type": "polygon", "group_id": None, "flags": {}}]}
    path = tmp_path / "f1.json"
    path.write_text(json.dumps(doc))
    return path


def test_unknown_labelme_label_names_the_config_keys(tmp_path: Path):
    path = _labelme(tmp_path, "stone")
    with pytest.raises(DataFormatError) as err:
        cost_from_labelme(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: shape 1: label 'stone' is not a class")
    assert "costs.label_mapping: {stone: <class>}" in msg and "costs.unknown_labels: ignore" in msg
    assert "mapping=" not in msg and "unknown='ignore'" not in msg
    with pytest.raises(DataFormatError, match=r"label 'lava' \(mapped from 'stone' by costs\.label_mapping\)"):
        cost_from_labelme(path, CostConfig(label_mapping={"stone": "lava"}))
    # the keys the fix names do work
    cm = cost_from_labelme(path, CostConfig(label_mapping={"stone": "rock"}))
    assert np.isinf(cm.cost[1:4, 5:8]).all()
    cm = cost_from_labelme(path, CostConfig(unknown_labels="ignore"))
    assert np.isfinite(cm.cost[1:4, 5:8]).all() and np.isinf(cm.cost[1:4, 1:4]).all()


def test_unknown_polygon_class_names_the_config_keys_and_mapping_applies():
    poly = box(0.5, 0.5, 2.5, 2.5)
    with pytest.raises(DataFormatError) as err:
        mask_from_polygons([("rock", poly), ("lava", poly)], 5, 7)
    msg = str(err.value)
    assert msg.startswith("shape 1: label 'lava' is not a class")
    assert "costs.label_mapping" in msg and "costs.unknown_labels: ignore" in msg
    mask = mask_from_polygons([("lava", poly), ("ugv", box(3.5, 0.5, 4.5, 1.5))], 5, 7,
                              CostConfig(label_mapping={"lava": "water", "ugv": None}))
    assert (mask[1:3, 1:3] == WATER).all() and mask.sum() == 4 * WATER
    assert not mask_from_polygons([("lava", poly)], 5, 7, CostConfig(unknown_labels="ignore")).any()
