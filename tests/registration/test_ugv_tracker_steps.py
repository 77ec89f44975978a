"""The phases of :class:`registration.ugv_tracker.UgvTracker`, one at a time.

A small scene with known answers: a 12 x 8 px vehicle (dark body, light deck) on a
random textured ground, seen by a still or a shifting camera, so that the canvas
geometry (scale 2, the seed at the canvas centre), the foreground, the candidates and
the state after each verdict can be computed by hand. The last test follows the
rendered vehicle over a real nadir photo when ../shared/realdata is there.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from numpy.typing import NDArray

from registration.geometry import compose, invert
from registration.ugv_tracker import UgvSeed, UgvTracker, UgvTrackerConfig, _Evidence, track_ugv
from scenes.coords import apply_homography
from scenes.errors import ConfigError, DataFormatError
from tests._paths import REALDATA

W, H = 200, 150
VW, VH = 12, 8  # the vehicle's box, px
EYE = np.eye(3)


def _ground(w: int = W, h: int = H) -> NDArray[np.uint8]:
    rng = np.random.default_rng(5)
    g = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 1.5)
    return np.clip((g - g.mean()) * 3 + 128, 0, 255).astype(np.uint8)


GROUND = _ground()


def _scene(x0: int, y0: int, ground: NDArray[np.uint8] = GROUND) -> NDArray[np.uint8]:
    """The ground with the vehicle's top-left pixel at (x0, y0)."""
    img = ground.copy()
    img[y0:y0 + VH, x0:x0 + VW] = (25, 25, 35)
    img[y0 + 2:y0 + VH - 2, x0 + 3:x0 + VW - 3] = (230, 225, 200)
    return img


def _centre(x0: float, y0: float) -> NDArray[np.float64]:
    return np.array([x0 + (VW - 1) / 2, y0 + (VH - 1) / 2])


def _seed(x0: int, y0: int, fid: str = "f0") -> UgvSeed:
    return UgvSeed(fid, _centre(x0, y0), (float(VW), float(VH)))


def _shift(dx: float, dy: float = 0.0) -> NDArray[np.float64]:
    return np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]])


class _Still:
    """An appearance tracker that never reports a box (the other sources decide); every
    instance is recorded with the box it was initialised on."""

    made: list[_Still]

    def init(self, image: NDArray[np.uint8], box: tuple[int, int, int, int]) -> None:
        self.shape, self.box = image.shape, box

    def update(self, image: NDArray[np.uint8]) -> tuple[bool, Any]:
        return False, None


def _factory() -> tuple[list[_Still], Any]:
    made: list[_Still] = []

    def make() -> _Still:
        t = _Still()
        made.append(t)
        return t

    return made, make


def _started(x0: int = 60, y0: int = 60, config: UgvTrackerConfig | None = None
             ) -> tuple[UgvTracker, list[_Still]]:
    made, make = _factory()
    tr = UgvTracker(config, make)
    tr.init(_seed(x0, y0), _scene(x0, y0))
    return tr, made


# ------------------------------------------------------------------ init

def test_init_sizes_the_canvas_and_reports_the_seed() -> None:
    made, make = _factory()
    tr = UgvTracker(UgvTrackerConfig(), make)
    seed = _seed(60, 60)
    obs = tr.init(seed, _scene(60, 60))
    # the 12 px side becomes canvas_target_px = 24: scale 2, the vehicle box 24 x 16 canvas px
    assert tr.k == 2.0 and (tr.bw, tr.bh) == (24, 16) and tr.size == 24.0
    np.testing.assert_allclose(apply_homography(tr.A, seed.xy_px[None])[0], [127.5, 127.5])
    assert np.array_equal(tr.pos, tr.centre) and tr.lost_for == 0 and not tr.vel.any()
    assert len(tr.seed_bank) == 1 + len(tr.cfg.seed_angles_deg)
    assert all(t.shape == (16, 24) for t in tr.seed_bank)
    assert len(made) == 1 and made[0].shape == (256, 256, 3) and made[0].box == (116, 120, 24, 16)
    assert len(tr.history) == 1 and np.array_equal(tr.history[0][1], EYE)
    assert obs.ok and obs.confidence == 1.0 and obs.meta["seed"] == "box" and obs.meta["init"]
    np.testing.assert_allclose(obs.xy_px, seed.xy_px, atol=1e-9)
    # the canvas box (116, 120) - (140, 136) mapped back: a quarter pixel around the vehicle
    assert obs.meta["box_px"] == [59.75, 59.75, 71.75, 67.75]


def test_init_refuses_a_seed_without_texture_and_update_needs_init() -> None:
    flat = np.full((H, W, 3), 128, np.uint8)
    with pytest.raises(DataFormatError, match="no texture"):
        UgvTracker(None, _factory()[1]).init(_seed(60, 60), flat)
    with pytest.raises(RuntimeError, match="before init"):
        UgvTracker(None, _factory()[1]).update("f1", _scene(60, 60), EYE)


# ------------------------------------------------------------------ predict and the canvas

def test_predict_moves_by_the_velocity_and_recentres_far_from_the_centre() -> None:
    tr, _ = _started()
    A0 = tr.A.copy()
    tr.vel = np.array([2.0, -1.0])
    pred, recentred = tr.predict()
    assert not recentred and np.array_equal(pred, tr.centre + [2.0, -1.0]) and np.array_equal(tr.A, A0)
    # 71 canvas px right of the centre (> 0.22 * 256): the canvas shifts to put it at the centre
    tr.pos = tr.centre + [70.0, 0.0]
    tr.vel = np.array([1.0, 0.0])
    ground_before = apply_homography(invert(A0), (tr.pos + tr.vel)[None])[0]
    pred, recentred = tr.predict()
    assert recentred
    np.testing.assert_allclose(pred, tr.centre, atol=1e-12)
    np.testing.assert_allclose(tr.pos, tr.centre - [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(tr.A, compose(_shift(-71.0), A0), atol=1e-12)
    # the same ground point, in seed px
    np.testing.assert_allclose(apply_homography(invert(tr.A), pred[None])[0], ground_before, atol=1e-9)


def test_to_canvas_removes_the_camera_motion() -> None:
    """The camera pans by (+7, +3) px over a still vehicle: through H_seed_from_cur the frame
    lands on the seed's canvas, the vehicle where the seed templates are."""
    big = _ground(260, 200)
    scene = _scene(90, 80, big)
    f0, f1 = scene[20:20 + H, 20:20 + W], scene[23:23 + H, 27:27 + W]
    made, make = _factory()
    tr = UgvTracker(None, make)
    tr.init(_seed(70, 60), f0)
    tr.H_seed_from_cur = compose(tr.H_seed_from_cur, _shift(7, 3))
    view = tr.to_canvas("f1", f1)
    assert view.frame_id == "f1" and view.frame_wh == (W, H) and view.grey.shape == (256, 256)
    np.testing.assert_array_equal(view.M, compose(tr.A, _shift(7, 3)))
    x, y, w, h = tr.box_at(tr.centre)
    diff = np.abs(view.grey[y:y + h, x:x + w].astype(np.float32) - tr.seed_bank[0])
    assert diff.max() <= 1.0
    # canvas row r is seed y (r - 127.5) / 2 + 63.5, frame-1 y 3 less: rows 0-5 lie above the frame
    assert not view.valid[:6].any() and view.valid[6:].all()


def test_foreground_is_the_moving_vehicle_against_the_median_background() -> None:
    cfg = UgvTrackerConfig(background_lags=(2, 4, 6))
    tr, _ = _started(30, 60, cfg)
    # 8 px per frame: the lagged vehicles are 16 px apart, so no canvas pixel (bilinear) sees two
    frames = [_scene(30 + 8 * t, 60) for t in range(8)]
    view = tr.to_canvas("f7", frames[7])
    assert tr.foreground(view) == (None, None)  # one frame of history: no background
    tr.history.extend((frames[t], EYE.copy()) for t in (1, 2))
    assert tr.foreground(view) == (None, None)  # lag 2 only: a background needs two lagged frames
    tr.history.append((frames[3], EYE.copy()))
    assert tr.foreground(view)[0] is not None  # lags 2 and 4
    tr.history.extend((frames[t], EYE.copy()) for t in (4, 5, 6))
    fg, bg_grey = tr.foreground(view)  # the background: median of frames 5, 3 and 1
    assert fg is not None and bg_grey is not None and fg.shape == bg_grey.shape == (256, 256)
    at = apply_homography(tr.A, _centre(86, 60)[None])[0]  # the vehicle in frame 7, canvas px
    np.testing.assert_allclose(at, [239.5, 127.5])
    x, y, w, h = tr.box_at(at)
    assert fg[y:y + h, x:x + w].mean() > 0.8
    outside = fg.copy()
    outside[y - 2:y + h + 2, x - 2:x + w + 2] = False
    assert not outside.any()  # the lagged vehicles are not in the median: no ghosts
    ground = tr.to_canvas("g", GROUND)
    assert np.abs(bg_grey.astype(int) - ground.grey.astype(int))[ground.valid].max() <= 1


def _set_off(mode: str, placed: bool) -> tuple[UgvTracker, NDArray[np.bool_], Any]:
    """A vehicle verified standing at x0 = 30 in the lagged frames (``placed``; else, as for
    frames it was not verified in, not) that has moved on by 12 px, less than its length:
    the tracker, the foreground it finds and the frame's evidence."""
    cfg = UgvTrackerConfig(background_lags=(2, 4, 6), leave_out_stood=mode)
    tr, _ = _started(30, 60, cfg)
    for _ in range(6):
        tr.remember(_scene(30, 60), tr.to_canvas("s", _scene(30, 60)).M)
        if placed:
            tr.placed[-1] = _centre(30, 60)
    view = tr.to_canvas("f7", _scene(42, 60))
    fg, bg = tr.foreground(view)
    assert fg is not None
    return tr, fg, tr.evidence(view, tr.centre, fg, bg)


def _blob_centre(tr: UgvTracker, fg: NDArray[np.bool_]) -> NDArray[np.float64]:
    ys, xs = np.nonzero(fg)
    return np.asarray(tr.seed_xy(np.array([xs.mean(), ys.mean()])))


def test_the_place_the_vehicle_stood_is_left_out_of_the_background() -> None:
    """``everywhere``: with its verified places left out, the blob of a vehicle that moved on
    is the part of it off its old place, within a fifth of its length of its centre; without
    them the median background holds it where it stood, and the blob is the vehicle plus
    that trail, centred behind it."""
    tol = UgvTrackerConfig().max_off_motion * VW  # the tracker's tolerance, 0.3 vehicle sizes
    tr, fg, _ = _set_off("everywhere", placed=True)
    assert float(np.linalg.norm(_blob_centre(tr, fg) - _centre(42, 60))) < 0.6 * tol
    tr, fg, _ = _set_off("everywhere", placed=False)
    assert float(np.linalg.norm(_blob_centre(tr, fg) - _centre(42, 60))) > tol


def test_by_default_the_stood_place_is_left_out_of_the_verdict_only() -> None:
    """``verdicts`` (the default): the foreground whose blobs become candidate positions is the
    plain one (the vehicle plus its trail, as with ``no``); the one that leaves the stood
    place out (as ``everywhere`` returns) is kept beside it, in ``fg_out``, for the verdict."""
    assert UgvTrackerConfig().leave_out_stood == "verdicts"
    tr_v, fg_v, ev = _set_off("verdicts", placed=True)
    tr_n, fg_n, _ = _set_off("no", placed=True)
    _, fg_e, _ = _set_off("everywhere", placed=True)
    assert np.array_equal(fg_v, fg_n) and tr_n.fg_out is None
    assert tr_v.fg_out is not None and np.array_equal(tr_v.fg_out, fg_e) and ev.fg_out is tr_v.fg_out
    assert not np.array_equal(fg_v, fg_e)


def test_the_verdict_takes_the_nearer_blob_centre() -> None:
    """The check that a moving vehicle sits on its blob's centre (``off_motion``) takes the
    nearer of the plain blob's and the stood-place-free blob's: a vehicle setting off is its
    blob plus its trail in the one, itself in the other. ``plain=True`` (the template bank's
    check) and an evidence without ``fg_out`` judge by the plain one alone."""
    cfg = UgvTrackerConfig()
    C = 64
    grey = np.zeros((C, C), np.uint8)
    valid = np.ones((C, C), bool)
    at = np.array([30.0 + (VW - 1) / 2, 20.0 + (VH - 1) / 2])  # the box at x 30-41, y 20-27
    plain = np.zeros((C, C), bool)
    plain[20:28, 22:42] = True  # the vehicle and an 8 px trail behind it: centre 4 px back
    out = np.zeros((C, C), bool)
    out[20:28, 30:42] = True  # the vehicle alone

    def evidence(fg_out: NDArray[np.bool_] | None) -> Any:
        return _Evidence(cfg, grey, valid, plain, grey, [], [], at, 50.0, VW, VH, moving=True, lost_for=0,
                         level=0.9, bg_valid=valid, fg_out=fg_out, out_valid=None if fg_out is None else valid)

    ev = evidence(out)
    assert ev.off_motion(at) == pytest.approx(0.0, abs=1e-6)
    assert ev.off_motion(at, plain=True) == pytest.approx(4.0, abs=1e-6)
    assert 4.0 > cfg.max_off_motion * max(VW, VH)  # the plain verdict would reject it
    assert evidence(None).off_motion(at) == pytest.approx(4.0, abs=1e-6)
    ahead = np.zeros((C, C), bool)
    ahead[20:28, 36:48] = True  # a stood-place-free blob further off than the plain one: the plain one
    assert evidence(ahead).off_motion(at) == pytest.approx(4.0, abs=1e-6)


@pytest.mark.parametrize(("given", "kept"), [(True, "everywhere"), (False, "no"), ("verdicts", "verdicts")])
def test_leave_out_stood_takes_yaml_booleans(given: Any, kept: str) -> None:
    assert UgvTrackerConfig(leave_out_stood=given).leave_out_stood == kept
    with pytest.raises(ConfigError, match="leave_out_stood must be no, verdicts or everywhere"):
        UgvTrackerConfig(leave_out_stood="sometimes")


# ------------------------------------------------------------------ evidence, candidates, verdicts

def test_evidence_gate_motion_and_level() -> None:
    tr, _ = _started()
    view = tr.to_canvas("f0", _scene(60, 60))
    ev = tr.evidence(view, tr.centre, None, None)
    assert ev.gate == 36.0 and not ev.moving and ev.level == 0.0 and len(ev.bank) == len(tr.seed_bank)
    tr.vel = np.array([0.0, 1.0])
    tr.lost_for = 10
    tr.levels.extend([0.9, 0.7, 0.8])
    tr.recent.appendleft(tr.seed_bank[:3])
    ev = tr.evidence(view, tr.centre, None, None)
    # 36 + 2 px per lost frame + 0.04 x the speed (1 px) x the lost frames squared
    assert ev.gate == 60.0 and ev.moving and ev.level == pytest.approx(0.8)
    assert len(ev.bank) == len(tr.seed_bank) + 3
    tr.lost_for = 40
    ev = tr.evidence(view, tr.centre, None, None)
    assert ev.gate == 96.0 and not ev.moving  # at most 4 sizes; coasting too long: no motion expected


def _next_frame(tr: UgvTracker, dx: int = 4, dy: int = 2) -> tuple[Any, Any, NDArray[np.float64]]:
    """The vehicle moved by (dx, dy) px (a still camera): the view, the evidence at the prediction,
    and the true position on the canvas."""
    pred, _ = tr.predict()
    view = tr.to_canvas("f1", _scene(60 + dx, 60 + dy))
    return view, tr.evidence(view, pred, None, None), tr.centre + [2.0 * dx, 2.0 * dy]


def test_candidates_and_rank_put_the_verified_vehicle_first() -> None:
    tr, _ = _started()
    view, ev, truth = _next_frame(tr)
    cands = tr.candidates(ev, False, None)
    assert [c.source for c in cands if c is not None] == ["template", "prediction"]
    template = cands[0]
    assert template is not None and template.appearance > 0.95 and np.allclose(template.xy, truth, atol=0.5)
    ranked = tr.rank(ev, cands)
    assert ranked[0][0] == 1.0 and ranked[0][2].source == "template" and ranked[0][4] == ""
    # a tracker box on the vehicle ties with the template: the tracker wins the tie
    on = tr.candidates(ev, True, tr.box_at(truth))
    ranked = tr.rank(ev, on)
    assert ranked[0][2].source == "tracker" and ranked[0][3] == pytest.approx(ranked[1][3])
    # a tracker box far outside the gate is rejected with the reason
    far = tr.rank(ev, tr.candidates(ev, True, tr.box_at(tr.centre + [80.0, 0.0])))
    (rejected,) = [s for s in far if s[2].source == "tracker"]
    assert rejected[0] == 0.0 and "canvas px from the prediction (gate 36)" in rejected[4]
    assert tr.rank(ev, [None, None]) == []


def test_a_candidate_at_the_frame_edge_needs_most_of_its_box_in_the_frame() -> None:
    tr, _ = _started()
    view, ev, truth = _next_frame(tr)
    x, y, w, h = tr.box_at(truth)
    ev.valid = ev.valid.copy()
    ev.valid[:, x + w - 2:] = False  # the frame ends 2 px before the box's right side (92 % in)
    near = ev.candidate(truth, "template", search=10)
    assert near is not None and near.appearance > 0.9 and np.allclose(near.xy, truth, atol=0.5)
    ev.valid[:, x + w - 5:] = False  # 79 % in: not there; the search may only end 2 px further in
    assert ev.candidate(truth, "template", search=0) is None
    inner = ev.candidate(truth, "template", search=10)
    assert inner is not None and inner.xy[0] <= truth[0] - 2 and inner.appearance < near.appearance


def test_a_strong_match_may_jump_where_no_background_frame_saw_it() -> None:
    """A jump of more than ``max_jump`` sizes needs a moving blob, unless no background frame
    saw the box (motion cannot tell: a large vehicle at the edge of a frame that follows it);
    then a strong match to the bank and the seed is enough, and a weaker one is not."""
    tr, _ = _started()
    tr.lost_for = 2
    pred, _ = tr.predict()
    view = tr.to_canvas("f1", _scene(74, 60))  # 14 px right: 28 canvas px, beyond 0.5 x 24
    truth = tr.centre + [28.0, 0.0]
    fg = np.zeros_like(view.valid)

    def verdict(seen: bool, config: UgvTrackerConfig | None = None) -> tuple[Any, str]:
        tr.fg_valid = view.valid.copy() if seen else np.zeros_like(view.valid)
        if config is not None:
            tr.cfg = config
        ev = tr.evidence(view, pred, fg, None)
        c = ev.candidate(truth, "template", search=2)
        assert c is not None and np.allclose(c.xy, truth, atol=0.5) and c.appearance > 0.95
        return c, ev.verdict(c)[1]

    c, why = verdict(seen=False)
    assert c.motion is None and why == ""
    c, why = verdict(seen=True)  # seen and not moving: a static look-alike
    assert c.motion == 0.0 and "jumps 28 canvas px from the prediction without a moving blob" in why
    c, why = verdict(seen=False, config=UgvTrackerConfig(strong_appearance=0.999))
    assert c.motion is None and "jumps 28 canvas px" in why
    # below the recent level (level - appearance_drop = 0.999): unseen, a strong match still
    # stands in for the moving blob (a vehicle coming out from under a crown); a weak one does not
    tr.levels.extend([1.0, 1.0, 1.0])
    c, why = verdict(seen=False, config=UgvTrackerConfig(appearance_drop=0.001, max_jump=5.0))
    assert c.appearance < 0.999 and why == ""
    c, why = verdict(seen=False, config=UgvTrackerConfig(appearance_drop=0.001, max_jump=5.0,
                                                         strong_appearance=0.999))
    assert "appearance fell to" in why


def test_after_a_long_loss_an_unseen_jump_must_match_the_seed_strongly_too() -> None:
    """The same unseen jump as above, the bank matching exactly but the seed's templates only
    at about 0.7 (they were taken in another light): taken after a short loss, refused after
    a loss longer than ``coast_frames``, when the search also looks under the frame's centre
    and a strong ground patch there is as likely as the UGV."""
    tr, _ = _started()
    exact = [t.copy() for t in tr.seed_bank]
    rng = np.random.default_rng(1)
    tr.seed_bank = [t + rng.normal(0, 1.0 * float(t.std()), t.shape).astype(np.float32) for t in exact]
    tr.recent.appendleft(exact)
    view = tr.to_canvas("f1", _scene(74, 60))
    truth = tr.centre + [28.0, 0.0]
    fg = np.zeros_like(view.valid)
    tr.fg_valid = np.zeros_like(view.valid)  # no background frame saw the box
    got = []
    for lost in (2, tr.cfg.coast_frames + 1):
        tr.lost_for = lost
        ev = tr.evidence(view, tr.centre.copy(), fg, None)
        c = ev.candidate(truth, "template", search=2)
        assert c is not None and c.motion is None and c.appearance > 0.95
        assert tr.cfg.min_appearance <= c.seed_appearance < tr.cfg.strong_appearance
        got.append(ev.verdict(c)[1])
    assert got[0] == "" and "jumps 28 canvas px from the prediction without a moving blob" in got[1]


def test_a_cast_shadow_is_not_foreground() -> None:
    """The ground darkened by a shadow keeps its colour; the vehicle replaces it."""
    tr, _ = _started()
    rng = np.random.default_rng(0)
    bg = rng.uniform(60, 200, (256, 256, 3)).astype(np.float32)
    cur = bg.copy()
    cur[20:60, 20:60] *= 0.55  # in shadow
    cur[100:140, 100:140] = (150, 40, 30)  # a rust-red body
    cur[180:220, 180:220] *= np.array([0.5, 0.8, 0.9], np.float32)  # darker and of another colour
    shadow = tr.cast_shadow(cur, bg)
    assert shadow[22:58, 22:58].mean() > 0.95
    assert shadow[100:140, 100:140].mean() < 0.05 and shadow[182:218, 182:218].mean() < 0.05


def test_the_seed_templates_turn_with_the_heading() -> None:
    """The vehicle first moved along +x and now moves along +y: a quarter turn clockwise on
    screen (image y points down), and the turned seed templates are the seed's canvas turned so."""
    tr, _ = _started()
    assert tr.turned_seed() == []  # the heading is not known yet
    tr.seed_dir, tr.vel = 0.0, np.array([0.0, 3.0])
    turned = tr.turned_seed()
    assert len(turned) == 3 and sorted(tr.turned) == [80, 90, 100]
    quarter = cv2.rotate(tr.seed_grey, cv2.ROTATE_90_CLOCKWISE)  # exact about the canvas centre
    x, y, w, h = tr.box_at(tr.centre)
    np.testing.assert_allclose(turned[1], quarter[y:y + h, x:x + w].astype(np.float32), atol=1.0)
    tr.vel = np.array([3.0, 0.2])  # 4 degrees off the first heading: the seed's own bank will do
    assert tr.turned_seed() == []


def test_follow_turn_measures_a_turn_without_motion() -> None:
    """Standing, the vehicle turns 20 degrees clockwise on screen and then 20 more: each
    rotation search finds the new heading from the last one, and the turned seed templates
    follow it although the velocity is zero; on the unturned canvas the heading stays put."""
    tr, _ = _started()
    tr.follow_turn(tr.seed_grey, tr.centre)
    assert tr.turn == 0.0 and tr.turned_seed() == []
    c = (float(tr.centre[0]), float(tr.centre[1]))
    for turned in (20, 40):
        R = cv2.getRotationMatrix2D(c, -float(turned), 1.0)  # clockwise on screen
        canvas = cv2.warpAffine(tr.seed_grey, R, tr.seed_grey.shape[::-1], flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
        tr.follow_turn(canvas, tr.centre)
        assert tr.turn == float(turned)
    assert tr.turn_now() == 40.0  # no velocity: the measured heading
    assert len(tr.turned_seed()) == 3 and {30, 40, 50} <= set(tr.turned)


def _pivot_scene(deg: float) -> NDArray[np.uint8]:
    """The ground with a 20 x 10 px vehicle, nose marked, centred at (80, 70) and turned ``deg``
    degrees clockwise on screen."""
    v = np.zeros((40, 40, 3), np.uint8)
    mask = np.zeros((40, 40), np.uint8)
    v[15:25, 10:30] = (25, 25, 35)
    v[17:23, 12:19] = (230, 225, 200)
    v[17:23, 24:29] = (240, 200, 40)
    mask[15:25, 10:30] = 255
    R = cv2.getRotationMatrix2D((19.5, 19.5), -deg, 1.0)
    v = cv2.warpAffine(v, R, (40, 40), flags=cv2.INTER_LINEAR)
    mask = cv2.warpAffine(mask, R, (40, 40), flags=cv2.INTER_LINEAR)
    img = GROUND.copy()
    patch = img[50:90, 60:100].astype(np.float32)
    a = (mask.astype(np.float32) / 255)[..., None]
    img[50:90, 60:100] = np.round(a * v + (1 - a) * patch).astype(np.uint8)
    return img


def test_a_vehicle_pivoting_in_place_is_held(monkeypatch: pytest.MonkeyPatch) -> None:
    """A skid-steer UGV turns round on the spot, 10 degrees a frame: no velocity tells its
    heading, the follow_turn measurement does, and every frame is ok at the vehicle; with the
    turn not followed, the seed's unturned templates lose it half-way round."""
    n = 19
    ids = [f"f{t}" for t in range(n)]
    imgs = {f: _pivot_scene(10.0 * t) for t, f in enumerate(ids)}
    seed = UgvSeed(ids[0], np.array([79.5, 69.5]), (20.0, 10.0))

    def run() -> dict[str, Any]:
        return track_ugv(ids, imgs.__getitem__, lambda a, b: EYE, seed, tracker_factory=_factory()[1])

    obs = run()
    assert all(o.ok for o in obs.values()), [(f, o.reason) for f, o in obs.items() if not o.ok]
    assert all(np.abs(o.xy_px - [79.5, 69.5]).max() < 2.0 for o in obs.values() if o.xy_px is not None)
    monkeypatch.setattr(UgvTracker, "follow_turn", lambda self, grey, xy, valid=None: None)
    assert not all(o.ok for o in run().values())


def test_accept_moves_smooths_the_velocity_and_grows_the_bank() -> None:
    tr, made = _started()
    view, ev, truth = _next_frame(tr)
    best = tr.rank(ev, tr.candidates(ev, False, None))[0]
    before = tr.pos.copy()
    obs = tr.accept(view, ev, best, {}, recentred=False)
    assert np.array_equal(tr.pos, best[2].xy)
    np.testing.assert_allclose(tr.vel, 0.35 * (best[2].xy - before))
    assert len(made) == 2 and made[1].box == tr.box_at(tr.pos)  # the template won: the tracker restarts there
    assert list(tr.levels) == [best[2].appearance]
    assert len(tr.recent) == 1 and len(tr.recent[0]) == 1 + len(tr.cfg.bank_angles_deg)
    assert obs.ok and obs.meta["winner"] == "template" and "reacquired" not in obs.meta
    np.testing.assert_allclose(obs.xy_px, _centre(64, 62), atol=0.3)


def test_accept_after_a_loss_is_a_reacquisition() -> None:
    tr, made = _started()
    tr.vel = np.array([0.5, 0.0])
    tr.lost_for = 3
    view, ev, _ = _next_frame(tr, 0, 0)
    best = tr.rank(ev, tr.candidates(ev, True, tr.box_at(tr.centre)))[0]
    assert best[2].source == "tracker"
    obs = tr.accept(view, ev, best, {}, recentred=False)
    assert obs.meta["reacquired"] and tr.lost_for == 0
    # lost for refresh_velocity_after (3) frames: the velocity restarts from the mean motion since
    # the last verified position (it stood still), not from the coasted guess
    assert np.array_equal(tr.vel, [0.0, 0.0]) and np.array_equal(tr.heading, [0.0, 0.0])
    tr1, _ = _started()
    tr1.vel = np.array([0.5, 0.0])
    tr1.lost_for = 1  # a short loss keeps the smoothed velocity
    view1, ev1, _ = _next_frame(tr1, 0, 0)
    tr1.accept(view1, ev1, tr1.rank(ev1, tr1.candidates(ev1, True, tr1.box_at(tr1.centre)))[0], {}, recentred=False)
    assert np.array_equal(tr1.vel, [0.5, 0.0])
    assert len(made) == 2  # re-initialised although the tracker won
    tr2, made2 = _started()
    view, ev, _ = _next_frame(tr2, 0, 0)
    tr2.accept(view, ev, tr2.rank(ev, tr2.candidates(ev, True, tr2.box_at(tr2.centre)))[0], {}, recentred=False)
    assert len(made2) == 1  # tracking, and the tracker won: it keeps running


def test_lose_and_coast_follow_the_prediction() -> None:
    tr, made = _started()
    view, ev, _ = _next_frame(tr)
    tr.vel = np.array([1.0, 0.0])
    tr.lost_for = 14
    pred = tr.centre + [1.0, 0.0]
    tr.lose(view, pred, [], {}, recentred=False)
    assert tr.lost_for == 15 and np.array_equal(tr.vel, [1.0, 0.0])  # coast_frames lost: still moving
    obs = tr.lose(view, pred, [], {}, recentred=False)
    assert tr.lost_for == 16 and np.array_equal(tr.vel, [0.8, 0.0])  # lost > coast_frames: slowing down
    assert np.array_equal(tr.pos, pred) and obs.status == "lost" and obs.confidence == 0.0
    assert obs.reason == "no candidate inside the canvas; position is the motion-compensated prediction"
    assert obs.meta["best_rejected"] is None and len(made) == 1
    rejected = (0.0, 0.4, tr.rank(ev, tr.candidates(ev, False, None))[0][2], 0.35, "not the vehicle")
    obs = tr.lose(view, pred, [rejected], {}, recentred=True)
    assert obs.reason.startswith("not the vehicle; ") and obs.confidence == 0.35
    assert obs.meta["best_rejected"] == "template" and len(made) == 2  # recentred: restarted
    obs = tr.coast_outside(view, pred, np.array([-20.0, 5.0]), {})
    assert obs.status == "lost" and "outside the frame ([-20.0, 5.0])" in obs.reason and tr.lost_for == 18


def _two(x0: int, y0: int, x1: int, y1: int) -> NDArray[np.uint8]:
    """The scene with the vehicle at (x0, y0) and a look-alike at (x1, y1)."""
    img = _scene(x0, y0)
    img[y1:y1 + VH, x1:x1 + VW] = (25, 25, 35)
    img[y1 + 2:y1 + VH - 2, x1 + 3:x1 + VW - 3] = (230, 225, 200)
    return img


def _moving_at(tr: UgvTracker, *xy_frame: tuple[float, float]) -> NDArray[np.bool_]:
    """A foreground with a vehicle-sized blob at each frame position (the vehicles that move)."""
    fg = np.zeros((tr.C, tr.C), bool)
    for x, y in xy_frame:
        bx, by, bw, bh = tr.box_at(apply_homography(tr.A, np.array([[x, y]]))[0])
        fg[by:by + bh, bx:bx + bw] = True
    return fg


def test_a_followed_look_alike_is_never_taken_for_the_ugv() -> None:
    tr, _ = _started(60, 60)
    # a look-alike 40 px (3.3 vehicle sizes) to the right moves: it is followed from this frame
    view = tr.to_canvas("f1", _two(60, 60, 100, 60))
    ev = tr.evidence(view, tr.centre, _moving_at(tr, _centre(60, 60), _centre(100, 60)), None)
    tr.spawn_others(ev, "f1")
    assert len(tr.others) == 1 and tr.others[0].since == "f1"
    other_can = apply_homography(tr.A, _centre(100, 60)[None])[0]
    np.testing.assert_allclose(tr.others[0].pos, other_can, atol=1.0)
    # it drives 4 px a frame down while the UGV stands: its own template follows it
    for t in range(1, 5):
        view = tr.to_canvas(f"f{t + 1}", _two(60, 60, 100, 60 + 4 * t))
        ev = tr.evidence(view, tr.centre, None, None)
        tr.follow_others(ev)
    (o,) = tr.others
    np.testing.assert_allclose(o.pos, other_can + [0.0, 32.0], atol=1.5)
    assert o.moved >= tr.size and o.unseen == 0 and o.vel[1] > 2.0
    # the UGV is lost and a candidate verifies on the look-alike: rejected as that vehicle; one on
    # the UGV is kept
    tr.lost_for = 2
    on_other = ev.candidate(o.pos, "template", search=2)
    on_ugv = ev.candidate(tr.centre, "template", search=2)
    assert on_other is not None and on_ugv is not None
    scored = tr.others_gate(ev, [(1.0, 1.0, on_other, 0.9, ""), (1.0, 0.9, on_ugv, 0.8, "")])
    assert scored[0][2] is on_ugv and scored[0][0] == 1.0
    assert scored[1][0] == 0.0 and "on another vehicle, followed since frame f1" in scored[1][4]
    # a still object is not a vehicle that was followed (a parked look-alike is left to the other
    # rules), and a patch of ground is never started as one
    tr2, _ = _started(60, 60)
    view = tr2.to_canvas("f1", _scene(60, 60))
    ev = tr2.evidence(view, tr2.centre, _moving_at(tr2, _centre(60, 60), _centre(100, 60)), None)
    tr2.spawn_others(ev, "f1")
    assert tr2.others == []
    # switched off
    tr3, _ = _started(60, 60, UgvTrackerConfig(others_within_sizes=0))
    view = tr3.to_canvas("f1", _two(60, 60, 100, 60))
    tr3.spawn_others(tr3.evidence(view, tr3.centre, _moving_at(tr3, _centre(100, 60)), None), "f1")
    assert tr3.others == []


def test_a_lost_ugv_keeps_following_a_look_alike_that_stops_at_its_prediction() -> None:
    """Convoy development seed 1: the follower stopped where the UGV had been lost, and was
    forgotten (it matched nearer the UGV's prediction than its own, and the canvas jumped to
    the frame's centre for the search), then re-acquired as the UGV. A tracked UGV keeps a
    doubtful match; a lost one's prediction is a guess, and the look-alike stays followed, on
    the canvas or off it."""
    tr, _ = _started(60, 60)
    view = tr.to_canvas("f1", _two(60, 60, 100, 60))
    tr.spawn_others(tr.evidence(view, tr.centre, _moving_at(tr, _centre(60, 60), _centre(100, 60)), None), "f1")
    for t in range(1, 5):  # it drives down 4 px a frame, then stops
        view = tr.to_canvas(f"f{t + 1}", _two(60, 60, 100, 60 + 4 * t))
        tr.follow_others(tr.evidence(view, tr.centre, None, None))
    (o,) = tr.others
    stopped = o.pos.copy()
    o.vel = np.array([0.0, 3.0])  # its constant-velocity guess runs on past where it stopped
    view = tr.to_canvas("f6", _two(60, 60, 100, 76))
    ev = tr.evidence(view, stopped.copy(), None, None)  # the UGV's prediction is on it
    tr.follow_others(ev)
    assert tr.others[0].unseen == 1  # tracked: the UGV keeps the doubtful match
    tr.others[0].pos, tr.others[0].vel, tr.others[0].unseen = stopped.copy(), np.array([0.0, 3.0]), 0
    tr.lost_for = 20
    tr.follow_others(ev)
    assert tr.others[0].unseen == 0
    np.testing.assert_allclose(tr.others[0].pos, stopped, atol=1.0)
    # the canvas jumps away (the search under the frame's centre): kept, coasting, not dropped
    tr.others[0].pos = np.array([-3.0 * tr.size, 5.0])
    tr.follow_others(ev)
    assert len(tr.others) == 1 and tr.others[0].unseen == 1
    for _ in range(tr.cfg.others_unseen_frames):
        tr.follow_others(ev)
    assert tr.others == []  # forgotten after others_unseen_frames


def test_a_long_loss_searches_by_turns_under_the_frame_centre_and_where_the_coast_stopped() -> None:
    for mode, expect in (("both", ["centre", "parked", "centre"]), ("centre", ["centre"] * 3),
                         ("prediction", ["parked"] * 3)):
        tr, _ = _started(60, 60, UgvTrackerConfig(lost_search=mode))  # type: ignore[arg-type]
        stopped = tr.centre + [10.0, -6.0]
        centre = apply_homography(tr.A, np.array([[(W - 1) / 2, (H - 1) / 2]]))[0]
        tr.pos, tr.vel, tr.lost_for = stopped.copy(), np.array([0.3, 0.0]), tr.cfg.coast_frames
        tr.search_lost(np.zeros((H, W), np.uint8))
        assert np.array_equal(tr.pos, stopped)  # not lost long enough yet
        got = []
        for _ in range(3):
            tr.lost_for += 1
            tr.search_lost(np.zeros((H, W), np.uint8))
            got.append("centre" if np.allclose(tr.pos, centre) else "parked" if np.allclose(tr.pos, stopped) else "?")
        assert got == expect, mode
        assert mode == "prediction" or not tr.vel.any()


def test_a_long_loss_reports_the_place_each_frame_searches() -> None:
    """The frames of a long loss report where they search: where the coast stopped, or the
    frame's centre (a drone following a UGV that drove on under cover keeps it near there),
    each with its reason; a short loss reports the prediction."""
    tr, _ = _started()
    stopped = tr.centre + [10.0, -6.0]
    stopped_px = apply_homography(invert(tr.A), stopped[None])[0]
    tr.last_ok = stopped.copy()
    tr.pos, tr.vel, tr.lost_for = stopped.copy(), np.zeros(2), tr.cfg.coast_frames + 1
    got = []
    for _ in range(3):  # lose() counts the lost frames
        tr.search_lost(np.zeros((H, W), np.uint8))
        pred, _ = tr.predict()
        obs = tr.lose(tr.to_canvas("f1", _scene(60, 60)), pred, [], {}, recentred=False)
        got.append((obs.reason.split("; ")[1], np.round(obs.xy_px, 6).tolist()))
    centre = ("position is the frame's centre, searched this frame", [(W - 1) / 2, (H - 1) / 2])
    parked = ("position is where the coast stopped", np.round(stopped_px, 6).tolist())
    assert got == [centre, parked, centre]
    tr.lost_for = 3  # a short loss: the prediction, as before
    tr.search_lost(np.zeros((H, W), np.uint8))
    obs = tr.lose(tr.to_canvas("f1", _scene(60, 60)), tr.centre, [], {}, recentred=False)
    assert obs.reason.endswith("position is the motion-compensated prediction")


def test_a_long_loss_puts_the_ugv_at_most_lost_reach_sizes_past_where_it_was_last_seen() -> None:
    """The coast ran 3 sizes on from the last verified position; a UGV that did not come out
    again is put half a size (``lost_reach_sizes``) along that way, not 3."""
    for reach, expect in ((0.5, 0.5), (0.0, 0.0), (5.0, 3.0)):
        tr, _ = _started(config=UgvTrackerConfig(lost_reach_sizes=reach))
        tr.last_ok = tr.centre.copy()
        tr.pos = tr.centre + [3.0 * tr.size * 0.6, 3.0 * tr.size * 0.8]
        tr.vel, tr.lost_for = np.zeros(2), tr.cfg.coast_frames + 2  # the parked place's turn
        tr.search_lost(np.zeros((H, W), np.uint8))
        assert tr.parked is not None
        np.testing.assert_allclose(apply_homography(tr.A, tr.parked[None])[0],
                                   tr.centre + [expect * tr.size * 0.6, expect * tr.size * 0.8], atol=1e-9)
    with pytest.raises(ConfigError, match="lost_reach_sizes"):
        UgvTrackerConfig(lost_reach_sizes=-1.0)


def test_a_coast_that_stopped_outside_the_frame_is_searched_on_its_nearest_edge() -> None:
    """A UGV lost as it left the frame comes back in where it left: the search is the
    coast's end moved onto the frame's nearest edge pixel; the position reported stays where
    the coast stopped."""
    tr, _ = _started()
    tr.H_seed_from_cur = _shift(5.0, 0.0)  # the camera has moved 5 px right since the seed
    outside_px = np.array([W + 15.0, 70.0])  # current-frame px, 15 px beyond the right edge
    tr.pos = apply_homography(compose(tr.A, tr.H_seed_from_cur), outside_px[None])[0]
    tr.last_ok = tr.pos.copy()  # it was last seen there, leaving
    tr.vel, tr.lost_for = np.zeros(2), tr.cfg.coast_frames + 1
    tr.search_lost(np.zeros((H, W), np.uint8))  # the centre's turn: the parked place is fixed now
    tr.lost_for += 1
    tr.search_lost(np.zeros((H, W), np.uint8))
    at = apply_homography(invert(compose(tr.A, tr.H_seed_from_cur)), tr.pos[None])[0]
    np.testing.assert_allclose(at, [W - 1.0, 70.0], atol=1e-9)
    np.testing.assert_allclose(tr.parked, [W + 20.0, 70.0], atol=1e-9)  # where it stopped, kept
    obs = tr.lose(tr.to_canvas("f1", _scene(60, 60)), tr.pos, [], {}, recentred=False)
    np.testing.assert_allclose(obs.xy_px, outside_px, atol=1e-9)
    inside = np.array([40.0, 30.0])
    np.testing.assert_array_equal(tr.in_frame(inside, W, H), inside)


def test_where_motion_cannot_tell_the_tracker_and_the_bank_agreeing_carry_a_fallen_appearance() -> None:
    """A third of the vehicle hidden (its appearance 0.79 against a recent 0.98) and no
    background to tell motion: the appearance tracker's box and the bank's own search on the
    same spot verify it; the bank's match alone does not, nor do the two apart."""
    tr, _ = _started()
    tr.levels.extend([0.98] * 5)
    pred, _ = tr.predict()
    img = _scene(60, 60)
    img[58:70, 60:65] = (90, 120, 60)  # the left 5 of the 12 px under a crown
    view = tr.to_canvas("f1", img)
    fg = np.zeros_like(view.valid)
    tr.fg_valid = np.zeros_like(view.valid)  # a background, but one that never saw this box
    ev = tr.evidence(view, pred, fg, None)
    both = tr.rank(ev, tr.candidates(ev, True, tr.box_at(tr.centre)))
    assert [(s[2].source, s[2].agreed, s[0]) for s in both[:2]] == [("tracker", True, 1.0), ("template", True, 1.0)]
    assert 0.675 <= both[0][2].appearance < 0.98 - tr.cfg.appearance_drop
    alone = tr.rank(ev, tr.candidates(ev, False, None))
    assert alone[0][0] == 0.0 and alone[0][4].startswith("appearance fell to 0.79 from a recent 0.98")
    apart = tr.rank(ev, tr.candidates(ev, True, tr.box_at(tr.centre + [6.0, 0.0])))
    assert not any(s[2].agreed for s in apart) and all(s[0] == 0.0 for s in apart)
    early = tr.evidence(view, pred, None, None)  # no background yet: too early to vouch
    assert all(s[0] == 0.0 for s in tr.rank(early, tr.candidates(early, True, tr.box_at(tr.centre))))
    tr.lost_for = tr.cfg.coast_frames + 1  # lost too long: continuity no longer vouches
    ev = tr.evidence(view, pred, fg, None)
    assert all(s[0] == 0.0 for s in tr.rank(ev, tr.candidates(ev, True, tr.box_at(tr.centre))))


def _scanned(tr: UgvTracker, tracks: list[tuple[int, int, int, int]], n: int = 19) -> NDArray[np.uint8]:
    """``n`` frames of a still camera into ``tr.frames``, each with a vehicle at ``(x0 + i * dx,
    y0 + i * dy)`` per ``(x0, y0, dx, dy)`` in ``tracks``; returns the last (grey)."""
    tr.frames.clear()
    for i in range(n):
        img = GROUND.copy()
        for x0, y0, dx, dy in tracks:
            x, y = x0 + i * dx, y0 + i * dy
            img[y:y + VH, x:x + VW] = (25, 25, 35)
            img[y + 2:y + VH - 2, x + 3:x + VW - 3] = (230, 225, 200)
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        tr.frames.append((grey, EYE))
    return grey


def test_a_long_loss_scans_the_whole_frame_for_the_moving_vehicle() -> None:
    """Lost long, the vehicle moves far off the canvas (which sees 128 px of the frame around
    (66, 64)): the scan finds it there, and that frame searches there; a standing one, or two
    alike, leave the search to the canvas's turns."""
    tr, _ = _started()
    tr.lost_for = tr.cfg.coast_frames + 1
    grey = _scanned(tr, [(160, 10, 0, 2)])  # moving down the right edge, 2 px / frame
    truth = _centre(160, 10 + 18 * 2)
    hit = tr.scan_frame(grey)
    assert hit is not None and float(np.linalg.norm(hit - truth)) <= 2.0
    tr.search_lost(grey)
    assert tr.searching == "scan" and not tr.vel.any()
    np.testing.assert_allclose(tr.pos, apply_homography(tr.A, hit[None])[0])
    obs = tr.lose(tr.to_canvas("f1", _scene(60, 60)), tr.pos.copy(), [], {}, recentred=False)
    assert obs.reason.endswith("position is a moving blob like the vehicle found in the whole frame, "
                               "searched this frame")
    np.testing.assert_allclose(obs.xy_px, hit, atol=1e-6)
    assert tr.scan_frame(_scanned(tr, [(160, 40, 0, 0)])) is None  # standing: nothing moves
    assert tr.scan_frame(_scanned(tr, [(160, 10, 0, 2), (20, 10, 0, 2)])) is None  # two alike: ambiguous
    assert tr.scan_frame(_scanned(tr, [(160, 10, 0, 2)], n=4)) is None  # too little history
    off, _ = _started(config=UgvTrackerConfig(scan_appearance=0.0))
    off.lost_for = off.cfg.coast_frames + 1
    off.search_lost(_scanned(off, [(160, 10, 0, 2)]))
    assert off.searching == "centre"  # no scan
    with pytest.raises(ConfigError, match="scan_appearance"):
        UgvTrackerConfig(scan_appearance=1.5)


def test_reacquired_after_a_long_loss_the_heading_is_the_patch_own_step() -> None:
    """The mean motion since the last verified position says nothing of a UGV that turned
    round while lost long: the heading and the velocity restart from the winner's own step
    since the previous frame (none: zero)."""
    tr, _ = _started()
    tr.last_ok = tr.centre - [200.0, 0.0]  # last seen far to the left
    tr.lost_for = tr.cfg.coast_frames + 5
    view, ev, _ = _next_frame(tr, 0, 0)
    ok, key, cand, conf, why = tr.rank(ev, tr.candidates(ev, True, tr.box_at(tr.centre)))[0]
    tr.accept(view, ev, (ok, key, replace(cand, step=np.array([0.0, -1.5])), conf, why), {}, recentred=False)
    assert np.array_equal(tr.heading, [0.0, -1.5]) and np.array_equal(tr.vel, [0.0, -1.5])
    tr2, _ = _started()
    tr2.last_ok, tr2.lost_for = tr2.centre - [200.0, 0.0], tr2.cfg.coast_frames + 5
    view, ev, _ = _next_frame(tr2, 0, 0)
    ok, key, cand, conf, why = tr2.rank(ev, tr2.candidates(ev, True, tr2.box_at(tr2.centre)))[0]
    tr2.accept(view, ev, (ok, key, replace(cand, step=None), conf, why), {}, recentred=False)
    assert not tr2.heading.any() and not tr2.vel.any()
    tr3, _ = _started()  # a short loss: the mean motion since the last verified position, as before
    tr3.last_ok, tr3.lost_for = tr3.centre - [20.0, 0.0], 4
    view, ev, _ = _next_frame(tr3, 0, 0)
    best = tr3.rank(ev, tr3.candidates(ev, True, tr3.box_at(tr3.centre)))[0]
    tr3.accept(view, ev, best, {}, recentred=False)
    np.testing.assert_allclose(tr3.vel, (best[2].xy - (tr3.centre - [20.0, 0.0])) / 5)


def test_lost_while_standing_the_background_takes_its_longest_lags() -> None:
    tr, _ = _started(60, 60)
    tr.history.extend((GROUND, EYE.copy()) for _ in range(tr.cfg.max_background_lag))
    assert tr.lags() == [4, 7, 10, 14, 18]  # standing and verified: the stop's own frames are fine
    tr.lost_for = 1  # lost while standing: it may be starting off, slowly
    assert tr.lags() == [13, 23, 33, 47, 60]
    tr.vel = np.array([3.0, 0.0])  # moving at 3 canvas px a frame: stretched to one size (24 px) in 8
    assert tr.lags() == [8, 14, 20, 28, 36]


# ------------------------------------------------------------------ update

def test_update_follows_a_moving_vehicle_and_is_what_track_ugv_does() -> None:
    n = 16
    ids = [f"f{t}" for t in range(n)]
    pos = [(40 + 3 * t, 50 + t) for t in range(n)]
    imgs = {f: _scene(*p) for f, p in zip(ids, pos, strict=True)}
    made, make = _factory()
    tr = UgvTracker(None, make)
    by_hand = {ids[0]: tr.init(_seed(*pos[0]), imgs[ids[0]])}
    A0 = tr.A.copy()
    for f in ids[1:]:
        by_hand[f] = tr.update(f, imgs[f], EYE)
        assert len(tr.history) == min(len(by_hand), max(tr.cfg.background_lags) + 1)
    assert all(o.ok for o in by_hand.values()), [o.reason for o in by_hand.values() if not o.ok]
    for f, p in zip(ids, pos, strict=True):
        assert by_hand[f].xy_px is not None
        assert np.abs(by_hand[f].xy_px - _centre(*p)).max() < 1.0
    assert not np.array_equal(tr.A, A0)  # 45 px = 90 canvas px: the canvas was re-centred
    np.testing.assert_allclose(tr.vel, [6.0, 2.0], atol=1.0)  # canvas px per frame
    wrapped = track_ugv(ids, imgs.__getitem__, lambda a, b: EYE, _seed(*pos[0]), tracker_factory=_factory()[1])
    for f in ids:
        a, b = by_hand[f], wrapped[f]
        assert a.status == b.status and a.reason == b.reason and a.confidence == b.confidence
        assert a.xy_px is not None and b.xy_px is not None and np.array_equal(a.xy_px, b.xy_px)


def test_a_canvas_wholly_off_the_frame_is_remembered_and_lost() -> None:
    """A long loss may search where the coast stopped, off the frame the camera now shows: the
    frame is kept (one entry per frame for the background's lags) and the update says lost."""
    tr, _ = _started(60, 60)
    tr.A = compose(_shift(-1200.0, -1000.0), tr.A)  # the canvas 600 x 500 frame px beyond the frame
    tr.remember(_scene(60, 60), compose(tr.A, tr.H_seed_from_cur))
    crop, _ = tr.history[-1]
    assert crop.size > 0 and len(tr.history) == 2
    obs = tr.update("f1", _scene(60, 60), EYE)
    assert obs.status == "lost" and "outside the frame" in obs.reason and len(tr.history) == 3


REAL = REALDATA / "drone_dataset_brighton_beach" / "images" / "DJI_0025.JPG"


def test_update_over_a_real_photo_chains_the_registration() -> None:
    """The rendered vehicle over a real nadir photo, the camera rotating and descending:
    each update composes the registration into ``H_seed_from_cur``, and every ok position
    is on the vehicle."""
    from synthetic.ugv_sim import SimConfig, render_sequence

    if not REAL.is_file():
        pytest.skip(f"{REAL} not present (set UDAV_REALDATA to the shared realdata folder)")
    photo = cv2.cvtColor(cv2.imread(str(REAL)), cv2.COLOR_BGR2RGB)
    photo = np.asarray(cv2.resize(photo, (1400, 788), interpolation=cv2.INTER_AREA), dtype=np.uint8)
    seq = render_sequence(photo, SimConfig(width=320, height=240, n_frames=30, seed=7, occlusion=False,
                                           rotation_deg=10.0, zoom=0.8))
    ids = seq.frame_ids
    x0, y0, x1, y1 = seq.boxes_px[0]
    seed = UgvSeed.from_box(ids[0], x0, y0, x1, y1)
    tr = UgvTracker()
    obs = {ids[0]: tr.init(seed, seq.load(ids[0]))}
    for i in range(1, len(ids)):
        obs[ids[i]] = tr.update(ids[i], seq.load(ids[i]), seq.true_H(ids[i - 1], ids[i]))
        truth = compose(invert(seq.H_photo_from_frame[0]), seq.H_photo_from_frame[i])
        np.testing.assert_allclose(tr.H_seed_from_cur, truth, rtol=1e-7, atol=1e-9)
    assert np.mean([o.ok for o in obs.values()]) >= 0.8
    for i, f in enumerate(ids):
        bx0, by0, bx1, by1 = seq.boxes_px[i]
        xy = obs[f].xy_px
        assert xy is not None
        if obs[f].ok:
            assert bx0 - 1 <= xy[0] <= bx1 + 1 and by0 - 1 <= xy[1] <= by1 + 1, f"frame {i}: ok off the vehicle"
    wrapped = track_ugv(ids, seq.load, seq.true_H, seed)
    assert [(o.status, o.reason) for o in obs.values()] == [(wrapped[f].status, wrapped[f].reason) for f in ids]


def test_leave_out_stood_from_yaml() -> None:
    """YAML 1.1 reads ``no`` as false: the run config still gets ``no``."""
    from scenes.config import from_dict

    assert from_dict(UgvTrackerConfig, yaml.safe_load("leave_out_stood: no")).leave_out_stood == "no"
    assert from_dict(UgvTrackerConfig, {"leave_out_stood": "everywhere"}).leave_out_stood == "everywhere"
    with pytest.raises(ConfigError, match="leave_out_stood"):
        from_dict(UgvTrackerConfig, {"leave_out_stood": "sometimes"})
