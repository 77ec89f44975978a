"""smart_resize against transformers, view mappings, conventions, crops."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vlm.geometry import (
    CONVENTIONS,
    DEFAULT_MAX_PIXELS,
    ModelView,
    answer_bounds,
    clamp_box,
    corridor_box,
    prepare_view,
    region_crop_box,
    smart_resize,
    to_image1,
    to_model,
)

sizes = st.integers(min_value=8, max_value=4000)


@settings(max_examples=100, deadline=None)
@given(sizes, sizes, st.sampled_from([16 * 28 * 28, 256 * 28 * 28, DEFAULT_MAX_PIXELS, 1280 * 28 * 28]))
def test_smart_resize_matches_transformers(h, w, max_pixels):
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize as hf

    if max(h, w) / min(h, w) > 200:
        with pytest.raises(ValueError):
            smart_resize(h, w, max_pixels=max_pixels)
        return
    ours = smart_resize(h, w, max_pixels=max_pixels)
    assert ours == hf(h, w, factor=28, min_pixels=56 * 56, max_pixels=max_pixels)
    assert ours[0] % 28 == 0 and ours[1] % 28 == 0
    assert ours[0] * ours[1] <= max_pixels or min(ours) == 28  # a side clamped to one factor


def test_smart_resize_is_idempotent_on_its_output():
    for h, w in [(1080, 1920), (3000, 4000), (500, 700), (90, 120)]:
        rh, rw = smart_resize(h, w)
        assert smart_resize(rh, rw) == (rh, rw)


def test_default_budget_on_a_uav_frame():
    # 768 visual tokens: a 1920 x 1080 frame becomes 28 x 20 patches of 28 px
    h, w = smart_resize(1080, 1920)
    assert (h, w) == (560, 1008)
    assert h * w <= 768 * 28 * 28
    assert (h // 28) * (w // 28) <= 768
    assert abs(w / h - 1920 / 1080) < 0.1


def _frame(h=300, w=500):
    return np.random.default_rng(0).integers(0, 255, size=(h, w, 3), dtype=np.uint8)


def test_prepare_view_size_and_idempotence():
    rgb = _frame()
    img = prepare_view(rgb, max_pixels=64 * 28 * 28)
    v = img.view
    assert img.rgb.shape == (v.height, v.width, 3)
    assert (v.height, v.width) == smart_resize(300, 500, max_pixels=64 * 28 * 28)
    assert v.is_full_frame and v.visual_tokens <= 64
    again = prepare_view(img.rgb, max_pixels=64 * 28 * 28)
    assert again.rgb.shape == img.rgb.shape and np.array_equal(again.rgb, img.rgb)


def test_bright_block_lands_where_the_view_mapping_says():
    rgb = np.zeros((600, 900, 3), np.uint8)
    rgb[300:330, 600:630] = 255  # block centred at x = 614.5, y = 314.5
    img = prepare_view(rgb, max_pixels=100 * 28 * 28)
    ys, xs = np.nonzero(img.rgb[:, :, 0] > 127)
    centre_view = np.array([xs.mean(), ys.mean()])
    np.testing.assert_allclose(img.view.image1_to_view([[614.5, 314.5]])[0], centre_view, atol=0.75)


def test_crop_view_maps_crop_pixels():
    rgb = _frame(400, 400)
    img = prepare_view(rgb, max_pixels=DEFAULT_MAX_PIXELS, crop_box=(100, 50, 212, 162))
    assert img.view.crop_box == (100, 50, 212, 162)
    # a 112 x 112 crop is kept at native size (multiple of 28, inside the budget)
    assert img.rgb.shape == (112, 112, 3)
    np.testing.assert_array_equal(img.rgb, rgb[50:162, 100:212])
    np.testing.assert_allclose(img.view.image1_to_view([[100, 50], [211, 161]]), [[0, 0], [111, 111]])


@settings(max_examples=100, deadline=None)
@given(st.integers(30, 3000), st.integers(30, 3000), st.sampled_from(CONVENTIONS),
       st.lists(st.tuples(st.floats(-0.5, 1.0), st.floats(-0.5, 1.0)), min_size=1, max_size=20))
def test_round_trip_each_convention(h, w, convention, rel):
    if max(h, w) / min(h, w) > 200:
        return
    rh, rw = smart_resize(h, w)
    view = ModelView((h, w), (0, 0, w, h), rh, rw)
    pts = np.array(rel) * [w, h]
    back = to_image1(to_model(pts, view, convention), view, convention)
    np.testing.assert_allclose(back, pts, atol=1e-8 * max(h, w))


def test_conventions_known_values():
    view = ModelView((1000, 2000), (0, 0, 2000, 1000), 504, 1008)
    centre = np.array([[999.5, 499.5]])  # the image centre in pixel-centre coordinates
    np.testing.assert_allclose(to_model(centre, view, "input_px"), [[503.5, 251.5]])
    np.testing.assert_allclose(to_model(centre, view, "norm1000"), [[500.0, 500.0]])
    np.testing.assert_allclose(to_model(centre, view, "image1_px"), centre)
    assert answer_bounds(view, "input_px") == (1008.0, 504.0)
    assert answer_bounds(view, "image1_px") == (2000.0, 1000.0)
    assert answer_bounds(view, "norm1000") == (1000.0, 1000.0)


def test_unknown_convention_is_a_config_error():
    from scenes.errors import ConfigError

    view = ModelView((10, 10), (0, 0, 10, 10), 28, 28)
    with pytest.raises(ConfigError):
        to_model([[1, 1]], view, "pixels")  # type: ignore[arg-type]


def test_corridor_box_contains_start_and_target_with_margin():
    c0, r0, c1, r1 = corridor_box([100, 200], [400, 260], (600, 800), margin_frac=0.25, min_side_px=112)
    assert c0 <= 100 - 75 and c1 >= 400 + 75
    assert r1 - r0 >= 112
    assert 0 <= c0 < c1 <= 800 and 0 <= r0 < r1 <= 600
    # clipped at the border
    box = corridor_box([2, 3], [50, 590], (600, 800))
    assert box[0] == 0 and box[3] == 600


def test_clamp_box_keeps_one_pixel():
    assert clamp_box((10.2, 10.2, 10.2, 10.2), (100, 100)) == (10, 10, 11, 11)


def test_region_crop_variants():
    kw = dict(region_box_xyxy=(100.0, 100.0, 160.0, 130.0), peak_samples_xy=[[140, 120], [150, 124]],
              image1_size=(600, 800), start_target_px=400.0, u_peak=0.2)
    assert region_crop_box("none", **kw) is None
    b0, b1, b2, b3 = region_crop_box("broad", **kw)
    assert b0 <= 100 and b1 <= 100 and b2 >= 160 and b3 >= 130
    p0, p1, p2, p3 = region_crop_box("peak", **kw, peak_scale=1.0)
    # centred on (145, 122) with side 2 * 0.2 * 400 = 160
    assert (p0 + p2) / 2 == pytest.approx(145.5, abs=1) and (p2 - p0) == pytest.approx(160, abs=2)
    assert (p1 + p3) / 2 == pytest.approx(122.5, abs=1)


@settings(max_examples=60, deadline=None)
@given(st.integers(60, 2000), st.integers(60, 2000), st.floats(0, 0.5), st.floats(0, 0.5),
       st.floats(0.1, 0.5), st.floats(0.1, 0.5), st.sampled_from([16, 64, 768]))
def test_crop_view_round_trip(h, w, fx, fy, fw, fh, tokens):
    c0, r0 = int(fx * w), int(fy * h)
    c1, r1 = max(c0 + 1, int((fx + fw) * w)), max(r0 + 1, int((fy + fh) * h))
    rgb = np.zeros((h, w, 3), np.uint8)
    img = prepare_view(rgb, tokens * 28 * 28, (c0, r0, c1, r1))
    pts = np.array([[c0, r0], [c1 - 1, r1 - 1], [(c0 + c1) / 2, (r0 + r1) / 2]], float)
    np.testing.assert_allclose(img.view.view_to_image1(img.view.image1_to_view(pts)), pts, atol=1e-8)
    # the crop's outer edges map to the view's outer edges
    x0, y0, x1, y1 = img.view.crop_box_image1_xyxy()
    np.testing.assert_allclose(img.view.image1_to_view([[x0, y0], [x1, y1]]),
                               [[-0.5, -0.5], [img.view.width - 0.5, img.view.height - 0.5]], atol=1e-9)
