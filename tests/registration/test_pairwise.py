"""register_pair: known homographies recovered; failures are failures with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from registration import PairStatus, RegistrationConfig, corner_error_px, register_pair
from registration.geometry import compose, invert
from registration.masks import keep_mask
from scenes.errors import ConfigError
from tests.registration.conftest import crop_pair, similarity

SIZE = (640, 480)
CASES = [
    similarity(0.0, 1.0, 25.0, -18.0, (320, 240)),
    similarity(4.0, 1.03, -40.0, 22.0, (320, 240), (2e-5, -1e-5)),
    similarity(-6.0, 0.97, 60.0, 35.0, (320, 240), (-3e-5, 2e-5)),
]


@pytest.mark.parametrize("detector", ["sift", "orb"])
@pytest.mark.parametrize("k", range(len(CASES)))
def test_known_homography_recovered_with_ecc(texture: np.ndarray, k: int, detector: str) -> None:
    H = CASES[k]
    ref, cur = crop_pair(texture, H, SIZE)
    res = register_pair(ref, cur, config=RegistrationConfig(detector=detector))  # type: ignore[arg-type]
    assert res.status == PairStatus.OK, res.reason
    # ECC refinement on a noise-free warp: well below a tenth of a pixel
    assert corner_error_px(res.H_ref_from_cur, H, *SIZE) < 0.1
    assert res.n_inliers >= 60 and 0 < res.inlier_ratio <= 1 and res.rmse_px < 2.0  # keypoint jitter
    assert res.method.startswith(detector)


@pytest.mark.parametrize("cfg", [RegistrationConfig(detector="orb", refine="none"),
                                 RegistrationConfig(detector="sift", refine="none", n_features=2000)])
def test_known_homography_recovered_features_only(texture: np.ndarray, cfg: RegistrationConfig) -> None:
    H = CASES[1]
    ref, cur = crop_pair(texture, H, SIZE)
    res = register_pair(ref, cur, config=cfg)
    assert res.ok, res.reason
    assert corner_error_px(res.H_ref_from_cur, H, *SIZE) < 0.5
    assert res.method.startswith(cfg.detector)


def test_working_resolution_result_is_full_resolution(texture: np.ndarray) -> None:
    H = CASES[2]
    ref, cur = crop_pair(texture, H, SIZE)
    res = register_pair(ref, cur, config=RegistrationConfig(working_max_side=320))
    assert res.ok, res.reason
    assert res.working_scale == pytest.approx(0.5)
    # at half resolution the error stays sub-pixel in full-resolution pixels
    assert corner_error_px(res.H_ref_from_cur, H, *SIZE) < 0.5


def test_swapping_the_frames_gives_the_inverse(texture: np.ndarray) -> None:
    ref, cur = crop_pair(texture, CASES[1], SIZE)
    fwd, bwd = register_pair(ref, cur), register_pair(cur, ref)
    assert fwd.ok and bwd.ok
    assert corner_error_px(compose(fwd.H_ref_from_cur, bwd.H_ref_from_cur), np.eye(3), *SIZE) < 0.1
    assert corner_error_px(fwd.H_cur_from_ref, invert(fwd.H_ref_from_cur), *SIZE) < 1e-9


def test_grey_input_works(texture: np.ndarray) -> None:
    ref, cur = crop_pair(texture, CASES[0], SIZE)
    res = register_pair(ref.mean(axis=2).astype(np.uint8), cur.mean(axis=2).astype(np.uint8))
    assert res.ok and corner_error_px(res.H_ref_from_cur, CASES[0], *SIZE) < 0.1


def test_moving_object_mask_keeps_the_estimate_on_the_ground(texture: np.ndarray) -> None:
    """A large textured object that moves differently from the ground is masked out."""
    H = CASES[0]
    ref, cur = crop_pair(texture, H, SIZE)
    patch = texture[600:840, 800:1100]  # 240 x 300 "vehicle"
    ref, cur = ref.copy(), cur.copy()
    ref[60:300, 40:340] = patch
    cur[200:440, 300:600] = patch  # moved much more than the ground
    ex_ref = np.zeros(ref.shape[:2], bool)
    ex_ref[60:300, 40:340] = True
    ex_cur = np.zeros(cur.shape[:2], bool)
    ex_cur[200:440, 300:600] = True
    masked = register_pair(ref, cur, mask_ref=keep_mask(ref.shape[:2], ex_ref, dilate_px=5),
                           mask_cur=keep_mask(cur.shape[:2], ex_cur, dilate_px=5))
    assert masked.ok, masked.reason
    assert corner_error_px(masked.H_ref_from_cur, H, *SIZE) < 0.3


def _assert_failed_honestly(res, fragment: str) -> None:
    assert res.status == PairStatus.FAILED
    assert fragment in res.reason
    assert np.all(np.isnan(res.H_ref_from_cur))  # never an identity
    assert not res.usable and res.to_json()["H_ref_from_cur"] is None


def test_textureless_frame_fails(texture: np.ndarray) -> None:
    ref, _ = crop_pair(texture, CASES[0], SIZE)
    flat = np.full_like(ref, 120)
    _assert_failed_honestly(register_pair(ref, flat), "textureless")
    _assert_failed_honestly(register_pair(flat, flat), "textureless")


def test_unrelated_images_are_not_ok(texture: np.ndarray) -> None:
    ref = texture[:480, :640]
    other = np.random.default_rng(0).integers(0, 256, ref.shape, dtype=np.uint8)
    res = register_pair(ref, other)
    assert res.status == PairStatus.FAILED, (res.status, res.reason)
    assert res.reason
    # a different part of the texture: no overlap
    res2 = register_pair(texture[:400, :500], texture[480:880, 650:1150])
    assert res2.status == PairStatus.FAILED, (res2.status, res2.reason)


def test_different_sizes_fail_with_a_reason(texture: np.ndarray) -> None:
    res = register_pair(texture[:480, :640], texture[:400, :600])
    _assert_failed_honestly(res, "different sizes")
    # allowed explicitly: a homography between different sizes is well defined
    ok = register_pair(texture[:480, :640], texture[:400, :600],
                       config=RegistrationConfig(require_same_size=False))
    assert ok.ok and corner_error_px(ok.H_ref_from_cur, np.eye(3), 600, 400) < 0.1


@pytest.mark.parametrize("bad", [None, "image.png", np.zeros((10, 10, 3), np.uint8), np.zeros((4, 50, 60, 3))])
def test_bad_input_fails_without_raising(texture: np.ndarray, bad: object) -> None:
    res = register_pair(texture[:480, :640], bad)
    _assert_failed_honestly(res, "bad input")


def test_prior_guides_matching(texture: np.ndarray) -> None:
    H = CASES[2]
    ref, cur = crop_pair(texture, H, SIZE)
    prior = compose(np.array([[1.0, 0, 3.0], [0, 1, -2.0], [0, 0, 1]]), H)  # 3-4 px off
    res = register_pair(ref, cur, H_init=prior)
    assert res.ok and res.details.get("prior") == "used"
    assert corner_error_px(res.H_ref_from_cur, H, *SIZE) < 0.1


def test_result_json_round_trip(texture: np.ndarray) -> None:
    from registration import RegistrationResult

    ref, cur = crop_pair(texture, CASES[1], SIZE)
    res = register_pair(ref, cur)
    back = RegistrationResult.from_json(res.to_json())
    np.testing.assert_allclose(back.H_ref_from_cur, res.H_ref_from_cur)
    assert back.status == res.status and back.n_inliers == res.n_inliers


def test_config_rejects_unknown_keys_and_bad_values() -> None:
    from scenes.config import from_dict

    with pytest.raises(ConfigError, match="did you mean"):
        from_dict(RegistrationConfig, {"detectr": "sift"})
    with pytest.raises(ConfigError):
        RegistrationConfig(ratio=1.5)
    with pytest.raises(ConfigError, match="affine_below_coverage 1.5 must lie in"):
        RegistrationConfig(affine_below_coverage=1.5)
    with pytest.raises(ConfigError, match="affine_significance 0 must lie in"):
        RegistrationConfig(affine_significance=0)
    with pytest.raises(ConfigError, match="mover_max_area -0.1 must lie in"):
        RegistrationConfig(mover_max_area=-0.1)
    cfg = from_dict(RegistrationConfig, {"detector": "sift", "quality": {"min_inliers_ok": 80}})
    assert cfg.quality.min_inliers_ok == 80 and cfg.hash != RegistrationConfig().hash


def _low_contrast(source: str = "grass") -> np.ndarray:
    """Grass at 8 % contrast on a smooth brightness ramp: the grey std passes the
    texture check but neither SIFT nor FAST/ORB find enough keypoints (like the Seneca
    NIR fields)."""
    import cv2
    from skimage import data

    g = cv2.resize(getattr(data, source)(), (1200, 900)).astype(float)
    yy, xx = np.mgrid[0:900, 0:1200]
    ramp = 40 * np.sin(xx / 300.0) + 30 * np.cos(yy / 250.0)
    return np.dstack([np.clip(128 + ramp + 0.08 * (g - g.mean()), 0, 255).astype(np.uint8)] * 3)


def test_low_contrast_pair_is_retried_with_clahe() -> None:
    H = CASES[1]
    ref, cur = crop_pair(_low_contrast(), H, SIZE)
    res = register_pair(ref, cur)
    assert res.ok, res.reason
    assert res.method.startswith(f"clahe+{RegistrationConfig().detector}") and res.details["clahe"] is True
    assert "keypoints" in res.details["first_attempt"]
    assert res.details["fine_contrast"] < RegistrationConfig().clahe_below
    assert corner_error_px(res.H_ref_from_cur, H, *SIZE) < 0.1
    # without the fallback the same pair fails, with the reason of the first attempt
    off = register_pair(ref, cur, config=RegistrationConfig(clahe_below=0))
    assert off.status == PairStatus.FAILED and "keypoints" in off.reason and off.details["clahe"] is False


def test_textured_pair_does_not_use_clahe(texture: np.ndarray) -> None:
    ref, cur = crop_pair(texture, CASES[2], SIZE)
    res = register_pair(ref, cur)
    assert res.ok and res.details["clahe"] is False and not res.method.startswith("clahe")
    assert res.details["fine_contrast"] >= RegistrationConfig().clahe_below


def test_low_contrast_unrelated_frames_fail_after_both_attempts() -> None:
    ref, _ = crop_pair(_low_contrast("grass"), np.eye(3), SIZE)
    cur, _ = crop_pair(_low_contrast("gravel"), np.eye(3), SIZE)
    res = register_pair(ref, cur)
    assert res.status == PairStatus.FAILED
    assert "also with CLAHE" in res.reason and np.all(np.isnan(res.H_ref_from_cur))


def test_affine_model_recovers_an_affine_motion_exactly(texture: np.ndarray) -> None:
    # a nadir step with yaw, a slight climb and terrain-slope shear: affine, no perspective
    A = similarity(3.0, 0.98, 30.0, -20.0, (320, 240))
    A[0, 1] += 0.02
    ref, cur = crop_pair(texture, A, SIZE)
    res = register_pair(ref, cur, config=RegistrationConfig(model="affine"))
    assert res.ok, res.reason
    assert "+affine" in res.method
    np.testing.assert_allclose(res.H_ref_from_cur[2], [0.0, 0.0, 1.0], atol=1e-12)
    assert corner_error_px(res.H_ref_from_cur, A, *SIZE) < 0.1
    assert res.details["refine"] == "accepted"


def test_affine_model_cannot_fit_a_strong_perspective(texture: np.ndarray) -> None:
    # a tilted camera: the homography is recovered, the affine model is off by pixels
    H = similarity(2.0, 1.0, 20.0, 10.0, (320, 240), (3e-4, -2e-4))
    ref, cur = crop_pair(texture, H, SIZE)
    full = register_pair(ref, cur, config=RegistrationConfig(refine="none"))
    aff = register_pair(ref, cur, config=RegistrationConfig(model="affine", refine="none"))
    assert full.ok and corner_error_px(full.H_ref_from_cur, H, *SIZE) < 0.5
    assert not aff.usable or corner_error_px(aff.H_ref_from_cur, H, *SIZE) > 5.0


def test_affine_model_needs_an_affine_estimator() -> None:
    with pytest.raises(ConfigError, match="rho"):
        RegistrationConfig(model="affine", estimator="rho")
    assert RegistrationConfig(model="affine").hash != RegistrationConfig().hash


def test_feature_cache_reuses_a_frame_and_misses_on_any_change(texture: np.ndarray) -> None:
    from registration.pairwise import FEATURES, detect

    ref, cur = crop_pair(texture, CASES[1], SIZE)
    grey = np.ascontiguousarray(ref[..., 1])
    mask = np.full(grey.shape, 255, np.uint8)
    cfg = RegistrationConfig()
    FEATURES.clear()
    p1, d1 = detect(grey, mask, cfg)
    p2, d2 = detect(grey.copy(), mask.copy(), cfg)  # equal content, other arrays: a hit
    assert (FEATURES.hits, FEATURES.misses) == (1, 1) and p2 is p1 and d2 is d1
    assert not p1.flags.writeable  # shared results are read-only
    mask[:, :50] = 0
    p3, _ = detect(grey, mask, cfg)  # another mask: a miss, and no keypoint under it
    assert FEATURES.misses == 2 and p3[:, 0].min() >= 50 - 1
    detect(grey, mask, RegistrationConfig(detector="orb"))  # another detector: a miss
    assert FEATURES.misses == 3
    size = FEATURES.size
    try:
        FEATURES.size = 0
        p4, _ = detect(grey, mask, cfg)
        assert p4 is not p3 and np.array_equal(p4, p3) and FEATURES.misses == 3
    finally:
        FEATURES.size = size
    # registration results do not depend on whether the features came from the cache
    FEATURES.clear()
    a = register_pair(ref, cur)
    b = register_pair(ref, cur)
    assert FEATURES.hits >= 2
    np.testing.assert_array_equal(a.H_ref_from_cur, b.H_ref_from_cur)


def test_torch_and_opencv_matchers_give_the_same_matches(texture: np.ndarray, monkeypatch) -> None:
    import registration.pairwise as pw

    ref, cur = crop_pair(texture, CASES[2], SIZE)
    mask = np.full(SIZE[::-1], 255, np.uint8)
    torch_cfg, cv_cfg = RegistrationConfig(matcher="torch"), RegistrationConfig(matcher="opencv")
    p_ref, d_ref = pw.detect(np.ascontiguousarray(ref[..., 0]), mask, torch_cfg)
    p_cur, d_cur = pw.detect(np.ascontiguousarray(cur[..., 0]), mask, torch_cfg)
    assert d_ref is not None and d_cur is not None and d_ref.dtype == np.float32 and len(d_cur) > 1000
    monkeypatch.setattr("registration.features.KNN_CHUNK", 300)  # several distance blocks
    a, b = pw.match(d_ref, d_cur, torch_cfg), pw.match(d_ref, d_cur, cv_cfg)
    assert len(a[0]) > 100
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    dt, it = pw.knn2(d_cur, d_ref, torch_cfg)
    do, io = pw.knn2(d_cur, d_ref, cv_cfg)
    np.testing.assert_array_equal(it[:, 0], io[:, 0])
    np.testing.assert_allclose(dt, do, rtol=1e-4, atol=1e-3)
    # one reference descriptor: no second neighbour, so no match passes the ratio test
    d1, i1 = pw.knn2(d_cur, d_ref[:1], torch_cfg)
    assert np.all(np.isinf(d1[:, 1])) and np.all(i1[:, 0] == 0)
    assert len(pw.match(d_ref[:1], d_cur, torch_cfg)[0]) == 0


def _points(rng: np.random.Generator, n: int, x: tuple[float, float], y: tuple[float, float]) -> np.ndarray:
    return np.column_stack([rng.uniform(*x, n), rng.uniform(*y, n)]).astype(np.float32)


def _mapped(H: np.ndarray, pts: np.ndarray, rng: np.random.Generator, shift: tuple[float, float] = (0.0, 0.0),
            noise: float = 0.4) -> np.ndarray:
    from scenes.coords import apply_homography

    out = apply_homography(H, pts.astype(np.float64)) + np.asarray(shift) + rng.normal(0, noise, pts.shape)
    return out.astype(np.float32)


def test_a_compact_cluster_moving_apart_from_the_ground_is_dropped_from_the_inliers() -> None:
    """The layout of the 150 px close-up's bad pairs (development seed 3: ~100 inliers in a
    third of the frame, 9-18 of them on the vehicle, which moved 10-15 working px against the
    ground): the vehicle's points are dropped and the homography of the rest is the ground's.
    Real perspective over the frame, or the same count of off points scattered over it
    (parallax, not one object), drops nothing."""
    from registration.pairwise import _drop_movers

    rng = np.random.default_rng(3)
    size = (800, 450)
    th = np.deg2rad(0.8)
    T = np.array([[np.cos(th), -np.sin(th), 9.0], [np.sin(th), np.cos(th), 4.0], [0, 0, 1]])
    ground = _points(rng, 90, (0, 420), (0, 260))
    car = _points(rng, 12, (300, 360), (190, 240))
    src = np.vstack([ground, car])
    dst = np.vstack([_mapped(T, ground, rng), _mapped(T, car, rng, shift=(11.0, -3.0))])
    details: dict = {}
    out = _drop_movers(src, dst, np.ones(len(src), bool), size, RegistrationConfig(), details)
    assert out is not None, details
    H, keep = out
    assert keep[:90].all() and not keep[90:].any()
    assert "12 of 102 inliers" in details["movers"]
    import cv2

    bent, _ = cv2.findHomography(src, dst, 0)  # all of them: the homography bends to take the car in
    e_rest, e_all = corner_error_px(H, T, *size), corner_error_px(bent, T, *size)
    assert e_rest < 1.5 and e_rest < 0.2 * e_all, (e_rest, e_all)
    # real perspective over the whole frame: the others' homography explains every point
    tilt = T @ np.array([[1, 0, 0], [0, 1, 0], [2e-4, 1e-4, 1.0]])
    wide = _points(rng, 300, (0, 800), (0, 450))
    assert _drop_movers(wide, _mapped(tilt, wide, rng), np.ones(300, bool), size, RegistrationConfig(), {}) is None
    # as many off points, scattered over the frame instead of on one object
    scattered = _points(rng, 12, (0, 420), (0, 260))
    src = np.vstack([ground, scattered])
    dst = np.vstack([_mapped(T, ground, rng), _mapped(T, scattered, rng, shift=(11.0, -3.0))])
    assert _drop_movers(src, dst, np.ones(len(src), bool), size, RegistrationConfig(), {}) is None
