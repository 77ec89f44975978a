"""The phases of :class:`registration.chain.SequenceRegistrar`, one at a time.

Most tests script the registrations (``_Scripted``: (i, j, kind) -> a given result) so
that each phase's bookkeeping -- bridges, keyframes, rejections, deferred cycle checks,
the release floor -- is checked against hand-computed answers; the rest register real
pixels (a textured mosaic, and two real nadir photos when ../shared/realdata is there).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from registration.chain import Link, SequenceRegistrar, link_key, register_sequence
from registration.config import SequenceConfig
from registration.geometry import corner_error_px
from registration.pairwise import RegistrationResult, failed
from registration.quality import PairStatus
from scenes.errors import DataFormatError
from tests._paths import REALDATA

W, H = 400, 300


def _shift(dx: float, dy: float = 0.0) -> NDArray[np.float64]:
    """``H_ref_from_cur`` of a camera that moved by (-dx, -dy): cur px (x, y) -> ref (x + dx, y + dy)."""
    return np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]])


def _ok(Hm: NDArray[np.float64]) -> RegistrationResult:
    return RegistrationResult(Hm, PairStatus.OK, "", 100, 90, 0.9, 0.5, 1.0, "test", 0.9, 0.8)


def _weak(Hm: NDArray[np.float64]) -> RegistrationResult:
    return RegistrationResult(Hm, PairStatus.WEAK, "few inliers", 40, 30, 0.7, 1.0, 1.0, "test", 0.9, 0.8)


def _no_pixels(fid: str) -> NDArray[np.uint8]:
    raise AssertionError(f"frame {fid} was loaded; the scripted registrar needs no pixels")


class _Scripted(SequenceRegistrar):
    """A registrar whose registrations are given: (i, j, kind) -> result (default: failed).

    Every call of :meth:`link` is recorded in ``calls`` as (i, j, kind, H_init, H_guess).
    """

    def __init__(self, n: int, script: dict[tuple[int, int, str], RegistrationResult], **cfg: Any) -> None:
        super().__init__([f"f{i}" for i in range(n)], _no_pixels, config=SequenceConfig(prefetch=0, **cfg),
                         size=lambda fid: (W, H))
        self.script = script
        self.calls: list[tuple[int, int, str, Any, Any]] = []

    def link(self, i: int, j: int, kind: str, H_init: NDArray[np.float64] | None = None,
             H_guess: NDArray[np.float64] | None = None) -> Link:
        self.calls.append((i, j, kind, H_init, H_guess))
        key = link_key(self.ids[i], self.ids[j], kind)
        if key in self.links:
            return self.links[key]
        res = self.script.get((i, j, kind)) or failed("not scripted")
        return self.keep(Link(self.ids[i], self.ids[j], kind, res, self.chash))


def _kinds(reg: _Scripted) -> list[tuple[int, int, str]]:
    return [(i, j, kind) for i, j, kind, _, _ in reg.calls]


# ------------------------------------------------------------------ the graph

def test_chained_takes_the_cheapest_path_and_weak_edges_cost_more() -> None:
    reg = _Scripted(3, {}, keyframes=False, cycle_checks=False)
    reg.keep(Link("f0", "f1", "consecutive", _ok(_shift(10))))
    reg.keep(Link("f1", "f2", "consecutive", _ok(_shift(12))))
    reg.keep(Link("f0", "f2", "bridge", _weak(_shift(30))))  # cost 4 > two ok hops
    assert [(i, c) for i, c, _ in reg.into[2]] == [(1, 1.0), (0, 4.0)]
    np.testing.assert_array_equal(reg.chained(0, 2), _shift(22))
    np.testing.assert_array_equal(reg.chained(1, 2), _shift(12))
    reg.keep(Link("f0", "f2", "keyframe", _ok(_shift(21))))  # one ok hop beats two
    np.testing.assert_array_equal(reg.chained(0, 2), _shift(21))
    # a failed link is recorded but is no edge; no path: None (never an identity)
    reg2 = _Scripted(3, {})
    reg2.keep(Link("f0", "f1", "consecutive", failed("no overlap")))
    assert "consecutive:f0->f1" in reg2.links and 1 not in reg2.into
    assert reg2.chained(0, 2) is None
    np.testing.assert_array_equal(reg2.chained(1, 1), np.eye(3))


def test_reject_marks_the_keyframe_link_and_removes_its_edge() -> None:
    reg = _Scripted(3, {})
    reg.keep(Link("f0", "f1", "consecutive", _ok(_shift(10))))
    reg.keep(Link("f1", "f2", "consecutive", _ok(_shift(10))))
    kl = reg.keep(Link("f0", "f2", "keyframe", _ok(_shift(50))))
    np.testing.assert_array_equal(reg.chained(0, 2), _shift(50))
    reg.reject(kl, "an outlier")
    assert reg.links[kl.key].result.details["keyframe_rejected"] == "an outlier"
    assert reg.links[kl.key].result.status == PairStatus.OK  # the estimate is kept, flagged
    assert [i for i, _, _ in reg.into[2]] == [1]
    np.testing.assert_array_equal(reg.chained(0, 2), _shift(20))
    out = reg.result()
    assert [len(c.frames) for c in out.chains] == [3]
    assert kl.key not in {lk.key for lk in out.edges()}


def test_link_reuses_made_and_cached_links_and_reports_new_ones(texture: NDArray[np.uint8]) -> None:
    frames = {f"f{i}": _crop(texture, 40 * i, 20 * i) for i in range(3)}
    loaded: list[str] = []
    new: list[str] = []

    def load(fid: str) -> NDArray[np.uint8]:
        loaded.append(fid)
        if fid == "f2":
            raise DataFormatError("cannot decode (corrupt)")
        return frames[fid]

    cfg = SequenceConfig(prefetch=0)
    cached = Link("f0", "f1", "consecutive", _ok(_shift(1)), cfg.hash)
    stale = Link("f0", "f1", "bridge", _ok(_shift(2)), "another hash")
    reg = SequenceRegistrar(list(frames), load, config=cfg, cache={cached.key: cached, stale.key: stale},
                            on_link=lambda lk: new.append(lk.key))
    assert reg.link(0, 1, "consecutive") is cached and loaded == [] and new == []
    bridge = reg.link(0, 1, "bridge")  # the cached one has another config hash: registered anew
    assert bridge is not stale and bridge.result.ok and new == ["bridge:f0->f1"]
    assert corner_error_px(bridge.result.H_ref_from_cur, _shift(40, 20), W, H) < 0.1
    assert reg.link(0, 1, "bridge") is bridge and new == ["bridge:f0->f1"]  # made once
    bad = reg.link(1, 2, "consecutive")
    assert bad.result.status == PairStatus.FAILED and "cannot read frame f2" in bad.result.reason
    assert set(loaded) == {"f0", "f1", "f2"} and len(loaded) == 3  # each frame prepared once
    reg.close()


# ------------------------------------------------------------------ phase 1: consecutive and bridges

def test_consecutive_links_use_the_previous_motion_and_failures_wait_for_a_bridge() -> None:
    script = {(0, 1, "consecutive"): _ok(_shift(10)), (1, 3, "bridge"): _ok(_shift(20)),
              (3, 4, "consecutive"): _ok(_shift(10))}
    reg = _Scripted(7, script, keyframes=False, cycle_checks=False, max_bridge=2)
    reg.link_consecutive(1)
    assert reg.calls[-1][4] is None  # no earlier pair: no motion guess
    assert reg.linked_to == {0: 1} and reg.failed_at == set()
    reg.link_consecutive(2)
    np.testing.assert_array_equal(reg.calls[-1][4], _shift(10))  # guided by (0, 1)
    assert reg.failed_at == {1}
    reg.link_bridges(2)  # (1, 2) itself just failed: nothing to bridge yet
    assert _kinds(reg) == [(0, 1, "consecutive"), (1, 2, "consecutive")]
    reg.link_consecutive(3)
    assert reg.calls[-1][4] is None  # (1, 2) failed: no guess
    reg.link_bridges(3)
    assert (1, 3, "bridge") in _kinds(reg) and (2, 3, "bridge") not in _kinds(reg)
    assert reg.linked_to == {0: 1, 1: 3} and reg.failed_at == {2}
    for j in (4, 5):
        reg.link_consecutive(j)
        reg.link_bridges(j)
    # (2, 3) failed: bridges (2, 4), (2, 5) tried (max_bridge 2), then given up at j = 6
    assert [k for k in _kinds(reg) if k[2] == "bridge"] == [(1, 3, "bridge"), (2, 4, "bridge"), (2, 5, "bridge")]
    assert reg.failed_at == {2, 4}
    reg.link_consecutive(6)
    reg.link_bridges(6)
    assert 2 not in reg.failed_at and (2, 6, "bridge") not in _kinds(reg)
    assert (4, 6, "bridge") in _kinds(reg)
    out = reg.result()
    assert [g.before for g in out.gaps] == ["f4", "f5"]  # f2 -> f3 is bridged by f1 -> f3


# ------------------------------------------------------------------ phase 2: keyframes

def _keyframe_registrar(script: dict[tuple[int, int, str], RegistrationResult], n: int = 8,
                        **cfg: Any) -> _Scripted:
    """Consecutive links of 10 px each, keyframe links as scripted."""
    base = {(t, t + 1, "consecutive"): _ok(_shift(10)) for t in range(n - 1)}
    reg = _Scripted(n, {**base, **script}, cycle_checks=False, **cfg)
    for j in range(1, n):
        reg.link_consecutive(j)
    return reg


def test_keyframe_link_accepted_then_skipped_by_the_stride() -> None:
    reg = _keyframe_registrar({(0, 2, "keyframe"): _ok(_shift(20.5))})
    reg.link_keyframe(1)
    assert reg.calls[-1][2] == "consecutive"  # j - key < 2: nothing to do
    reg.link_keyframe(2)
    i, j, kind, H_init, _ = reg.calls[-1]
    assert (i, j, kind) == (0, 2, "keyframe")
    np.testing.assert_array_equal(H_init, _shift(20))  # the chained estimate is the prior
    assert reg.spans == [(0, 2)] and reg.key == 0 and reg.last_linked == 2
    assert reg.disagreements == {"f0": [pytest.approx(0.5)]} and reg.consistent  # 0.5 px <= 1 px
    n_calls = len(reg.calls)
    reg.link_keyframe(3)  # the chain agreed: frame 3 reaches the keyframe through frame 2
    assert len(reg.calls) == n_calls
    assert reg.skipped == {"keyframe: the chain agreed with the last keyframe link (stride)": 1}
    reg.link_keyframe(4)  # the stride is over: linked again (failed here: a new keyframe)
    assert _kinds(reg)[-1] == (0, 4, "keyframe")
    assert reg.key == reg.last_linked == 3 and not reg.consistent


def test_a_keyframe_link_far_from_the_chain_is_rejected() -> None:
    reg = _keyframe_registrar({(0, 2, "keyframe"): _ok(_shift(60))})
    reg.link_keyframe(2)
    lk = reg.links["keyframe:f0->f2"]
    why = lk.result.details["keyframe_rejected"]
    assert why.startswith("direct estimate 40.0 px from the chained one > 25")
    assert reg.key == reg.last_linked == 1 and not reg.consistent and reg.spans == []
    assert [i for i, _, _ in reg.into[2]] == [1]
    assert reg.disagreements == {}


def test_a_new_keyframe_starts_when_the_overlap_runs_out() -> None:
    reg = _keyframe_registrar({(0, 2, "keyframe"): _ok(_shift(20)), (0, 4, "keyframe"): _ok(_shift(40))},
                              keyframe_min_overlap=0.87)
    reg.link_keyframe(2)  # 20 px of 400: overlap 0.95
    reg.link_keyframe(3)  # consistent: stride
    assert reg.spans == [(0, 2)] and reg.consistent
    reg.link_keyframe(4)  # 40 px: overlap 0.9
    assert reg.spans == [(0, 2), (0, 4)]
    reg.link_keyframe(5)
    reg.link_keyframe(6)  # 60 px: overlap 0.85 < 0.87 - no direct link, the previous frame is the keyframe
    assert reg.key == reg.last_linked == 5 and reg.consistent  # the chain still agreed
    assert _kinds(reg)[-1] == (0, 4, "keyframe")
    reg.link_keyframe(7)  # j - last_linked = 2: linked to the new keyframe (failed here)
    assert _kinds(reg)[-1] == (5, 7, "keyframe")
    assert reg.key == reg.last_linked == 6 and not reg.consistent


# ------------------------------------------------------------------ phase 3: cycle checks

def test_cycle_checks_now_deferred_or_skipped_when_spanned() -> None:
    script = {(t, t + 1, "consecutive"): _ok(_shift(10)) for t in range(9)}
    reg = _Scripted(10, script, keyframes=True, cycle_check_every=5, keyframe_stride=2)
    for j in range(1, 10):
        reg.link_consecutive(j)
    reg.check_cycle(1)  # no triple yet
    assert not reg.pending and (0, 2, "skip2") not in _kinds(reg)
    reg.check_cycle(2)  # t = 0: a drift sample, checked now
    assert (0, 2, "skip2") in _kinds(reg) and not reg.pending
    reg.spans.append((1, 4))  # an accepted keyframe link spans t = 1 and t = 2
    reg.check_cycle(3)
    assert reg.pending == [] and reg.skipped == {
        "skip2: spanned by an accepted keyframe link (a loop check over more frames)": 1}
    reg.check_cycle(4)  # t = 2: spanned too
    reg.check_cycle(5)  # t = 3: a keyframe link could still span it (until j = 3 + 1 + stride)
    assert reg.pending == [3]
    reg.check_cycle(6)
    assert reg.pending == [4] and (3, 5, "skip2") in _kinds(reg)
    reg.key = 6  # the keyframe moved past t = 4: nothing can span it any more
    reg.resolve(6)
    assert reg.pending == [] and (4, 6, "skip2") in _kinds(reg)
    reg.pending = [7]
    reg.flush()  # the end of the sequence decides everything
    assert reg.pending == [] and (7, 9, "skip2") in _kinds(reg)


def test_check_triple_needs_both_pairs_and_overlap() -> None:
    script = {(0, 1, "consecutive"): _ok(_shift(150)), (1, 2, "consecutive"): _ok(_shift(160)),
              (2, 3, "consecutive"): _ok(_shift(10))}
    reg = _Scripted(5, script)
    for j in range(1, 5):
        reg.link_consecutive(j)
    reg.check_triple(0)  # 310 px of 400: overlap 0.225 < min_overlap_ok 0.25
    reg.check_triple(2)  # (3, 4) failed
    assert not [k for k in _kinds(reg) if k[2] == "skip2"]
    reg.keep(Link("f3", "f4", "consecutive", _ok(_shift(10))))
    reg.check_triple(2)
    assert _kinds(reg)[-1] == (2, 4, "skip2")


def test_result_reports_cycle_errors_and_keyframe_disagreements() -> None:
    script = {(0, 1, "consecutive"): _ok(_shift(10)), (1, 2, "consecutive"): _ok(_shift(10)),
              (0, 2, "skip2"): _ok(_shift(22)), (2, 3, "consecutive"): _ok(_shift(5)),
              (1, 3, "skip2"): _ok(_shift(15))}
    reg = _Scripted(4, script, keyframes=False)
    for j in range(1, 4):
        reg.step(j)
    out = reg.result()
    (chain,) = out.chains
    assert chain.cycle_errors_px == pytest.approx((2.0, 0.0))
    assert out.frame_sizes == {f: (W, H) for f in reg.ids}
    reg.disagreements["f0"] = [0.25]
    assert reg.result().chains[0].keyframe_disagreement_px == (0.25,)


# ------------------------------------------------------------------ phase 4: release

def test_release_keeps_the_keyframe_bridge_starts_and_pending_triples() -> None:
    reg = _Scripted(20, {}, max_bridge=3)
    floors: list[int] = []
    reg.frames.release_before = floors.append  # type: ignore[method-assign]
    reg.key = 8
    reg.release(10)
    reg.pending = [5]
    reg.release(10)
    reg.key = 0
    reg.pending = []
    reg.release(2)
    assert floors == [6, 5, 0]  # min(key, j - max_bridge - 1, pending), never below 0


# ------------------------------------------------------------------ real pixels

def _crop(texture: NDArray[np.uint8], dx: float, dy: float) -> NDArray[np.uint8]:
    """A W x H view of the texture whose top-left corner is at (100 + dx, 80 + dy)."""
    T = _shift(100 + dx, 80 + dy)
    return np.asarray(cv2.warpPerspective(texture, T, (W, H), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR),
                      dtype=np.uint8)


def test_stepping_by_hand_is_register_sequence(texture: NDArray[np.uint8]) -> None:
    offsets = [(30.0 * i, 12.0 * i) for i in range(6)]
    imgs = {f"f{i}": _crop(texture, *o) for i, o in enumerate(offsets)}
    ids = list(imgs)
    cfg = SequenceConfig(prefetch=0)
    reg = SequenceRegistrar(ids, imgs.__getitem__, config=cfg)
    try:
        reg.step(1)
        lk = reg.links["consecutive:f0->f1"]
        assert lk.result.ok
        assert corner_error_px(lk.result.H_ref_from_cur, _shift(30, 12), W, H) < 0.1
        assert reg.linked_to == {0: 1} and not reg.failed_at and reg.key == 0
        reg.step(2)
        assert {"consecutive:f1->f2", "keyframe:f0->f2", "skip2:f0->f2"} <= set(reg.links)
        assert reg.spans == [(0, 2)] and reg.consistent
        for j in range(3, len(ids)):
            reg.step(j)
        reg.flush()
    finally:
        reg.close()
    by_hand = reg.result()
    wrapped = register_sequence(ids, imgs.__getitem__, config=cfg)
    assert [lk.key for lk in by_hand.links] == [lk.key for lk in wrapped.links]
    for a, b in zip(by_hand.links, wrapped.links, strict=True):
        assert a.result.status == b.result.status
        assert np.array_equal(a.result.H_ref_from_cur, b.result.H_ref_from_cur, equal_nan=True)
    assert by_hand.skipped == wrapped.skipped and by_hand.chains == wrapped.chains
    c = by_hand.H_between("f0", "f5")
    assert c is not None and corner_error_px(c.H_ref_from_cur, _shift(150, 60), W, H) < 0.3


BRIGHTON = REALDATA / "drone_dataset_brighton_beach" / "images"


def test_a_step_on_real_photos() -> None:
    """Two consecutive Brighton stills (the drone flies along the image's y axis, about half
    a frame per photo), then the last photo of the survey, ~85 m away (no overlap)."""
    paths = sorted(BRIGHTON.glob("*.JPG")) if BRIGHTON.is_dir() else []
    if len(paths) < 18:
        pytest.skip(f"real data not present: {BRIGHTON}")
    picked = {p.stem: p for p in (paths[0], paths[1], paths[-1])}

    def load(fid: str) -> NDArray[np.uint8]:  # (562, 1000) grey, a quarter of the photo's side
        img = cv2.imread(str(picked[fid]), cv2.IMREAD_GRAYSCALE)
        return np.asarray(cv2.resize(img, (1000, 562), interpolation=cv2.INTER_AREA), dtype=np.uint8)

    reg = SequenceRegistrar(list(picked), load, config=SequenceConfig(prefetch=0))
    try:
        a, b, c = reg.ids
        reg.link_consecutive(1)
        res = reg.links[link_key(a, b, "consecutive")].result
        assert res.status == PairStatus.OK, res.reason
        centre = np.array([499.5, 280.5, 1.0])
        moved = res.H_ref_from_cur @ centre
        assert 0.25 * 562 < abs(moved[1] / moved[2] - centre[1]) < 0.75 * 562
        assert reg.linked_to == {0: 1}
        reg.link_consecutive(2)
        bad = reg.links[link_key(b, c, "consecutive")].result
        assert bad.status == PairStatus.FAILED and bad.reason and reg.failed_at == {1}
        reg.link_bridges(2)  # (1, 2) just failed: no bridge yet
        assert reg.failed_at == {1}
    finally:
        reg.close()
    out = reg.result()
    assert [g.before for g in out.gaps] == [b]
    assert [ch.frames for ch in out.chains] == [(a, b), (c,)]
