"""Sequence registration: bridges over bad frames, cuts with gaps, keyframes, resume, JSON."""

from __future__ import annotations

import numpy as np
import pytest

from registration.chain import SequenceRegistration, register_sequence
from registration.config import SequenceConfig
from registration.geometry import compose, corner_error_px, invert
from scenes.errors import DataFormatError
from tests.registration.conftest import similarity

W, H = 400, 300


def make_sequence(texture: np.ndarray, n: int, step: float = 45.0) -> tuple[list[str], dict[str, np.ndarray],
                                                                           dict[str, np.ndarray]]:
    """Frames flying right/down over the texture; truth: frame id -> H_tex_from_frame."""
    import cv2

    ids = [f"f{i:02d}" for i in range(n)]
    imgs, truth = {}, {}
    for i, fid in enumerate(ids):
        H_tex_from_frame = compose(np.array([[1.0, 0, 60 + step * i], [0, 1, 40 + 0.5 * step * i], [0, 0, 1]]),
                                   similarity(1.5 * np.sin(i), 1.0 + 0.01 * np.cos(i), 0, 0, (W / 2, H / 2)))
        truth[fid] = H_tex_from_frame
        imgs[fid] = cv2.warpPerspective(texture, H_tex_from_frame, (W, H),
                                        flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    return ids, imgs, truth


def true_H(truth: dict[str, np.ndarray], ref: str, cur: str) -> np.ndarray:
    return compose(invert(truth[ref]), truth[cur])


FAST = SequenceConfig(keyframes=False, cycle_checks=False)


def test_consecutive_chain_matches_truth(texture: np.ndarray) -> None:
    ids, imgs, truth = make_sequence(texture, 5)
    reg = register_sequence(ids, imgs.__getitem__, config=FAST)
    assert all(lk.result.ok for lk in reg.consecutive())
    assert len(reg.chains) == 1 and not reg.gaps
    for lk in reg.consecutive():
        assert corner_error_px(lk.result.H_ref_from_cur, true_H(truth, lk.ref, lk.cur), W, H) < 0.1
    c = reg.H_between(ids[0], ids[4])
    assert c is not None and c.hops == 4
    assert corner_error_px(c.H_ref_from_cur, true_H(truth, ids[0], ids[4]), W, H) < 0.3
    # the reverse direction is the inverse
    back = reg.H_between(ids[4], ids[0])
    assert back is not None
    np.testing.assert_allclose(compose(c.H_ref_from_cur, back.H_ref_from_cur), np.eye(3), atol=1e-9)


@pytest.mark.parametrize("corruption", ["unreadable", "noise"])
def test_bridge_over_a_corrupted_frame(texture: np.ndarray, corruption: str) -> None:
    ids, imgs, truth = make_sequence(texture, 5)
    bad = ids[2]
    if corruption == "noise":
        imgs[bad] = np.random.default_rng(1).integers(0, 256, imgs[bad].shape, dtype=np.uint8)

    def load(fid: str) -> np.ndarray:
        if fid == bad and corruption == "unreadable":
            raise DataFormatError("cannot decode image (corrupt).", path=f"frames/{fid}.jpg")
        return imgs[fid]

    reg = register_sequence(ids, load, config=FAST)
    by = {(lk.ref, lk.cur, lk.kind): lk for lk in reg.links}
    failed = by[(ids[1], ids[2], "consecutive")].result
    assert failed.status == "failed" and failed.reason
    if corruption == "unreadable":
        assert "cannot decode" in failed.reason
    bridge = by[(ids[1], ids[3], "bridge")].result
    assert bridge.ok, bridge.reason
    # the main chain steps over the bad frame; no cut separates frame 1 from frame 3
    main = reg.chain_of(ids[0])
    assert main is not None and ids[3] in main.frames and ids[4] in main.frames and bad not in main.frames
    assert not reg.gaps
    c = reg.H_between(ids[0], ids[4])
    assert c is not None and "bridge" in c.kinds
    assert corner_error_px(c.H_ref_from_cur, true_H(truth, ids[0], ids[4]), W, H) < 0.3


def test_cut_when_nothing_registers(texture: np.ndarray) -> None:
    ids, imgs, _ = make_sequence(texture, 4)
    rng = np.random.default_rng(2)
    imgs[ids[2]] = rng.integers(0, 256, imgs[ids[2]].shape, dtype=np.uint8)
    imgs[ids[3]] = np.full_like(imgs[ids[3]], 90)  # textureless
    reg = register_sequence(ids, imgs.__getitem__, config=SequenceConfig(keyframes=False, cycle_checks=False,
                                                                         max_bridge=2))
    assert [g.before for g in reg.gaps] == [ids[1], ids[2]]
    assert all(g.reason for g in reg.gaps)
    assert reg.chain_of(ids[0]) is not None and reg.chain_of(ids[0]).frames == tuple(ids[:2])
    assert reg.H_between(ids[0], ids[3]) is None  # never an identity across a cut


def test_keyframes_cut_drift_and_report_it(texture: np.ndarray) -> None:
    ids, imgs, truth = make_sequence(texture, 6, step=30.0)
    reg = register_sequence(ids, imgs.__getitem__, config=SequenceConfig())
    kinds = {lk.kind for lk in reg.links}
    assert {"consecutive", "keyframe", "skip2"} <= kinds
    c = reg.H_between(ids[0], ids[5])
    assert c is not None and c.hops < 5  # a direct keyframe link is preferred
    assert corner_error_px(c.H_ref_from_cur, true_H(truth, ids[0], ids[5]), W, H) < 0.2
    chain = reg.chain_of(ids[0])
    assert chain is not None and chain.drift_px is not None and chain.drift_px < 0.2
    assert len(chain.keyframe_disagreement_px) >= 1


def test_json_round_trip_and_resume(texture: np.ndarray, tmp_path) -> None:
    from registration.store import cached_links, read_registration, write_registration

    ids, imgs, _ = make_sequence(texture, 4)
    reg = register_sequence(ids, imgs.__getitem__, config=FAST)
    path = write_registration(tmp_path, reg, FAST)
    back = read_registration(path)
    assert isinstance(back, SequenceRegistration) and back.frame_ids == reg.frame_ids
    for a, b in zip(reg.links, back.links, strict=True):
        assert a.key == b.key and a.result.status == b.result.status
        if a.result.usable:
            np.testing.assert_allclose(a.result.H_ref_from_cur, b.result.H_ref_from_cur, rtol=1e-9, atol=1e-9)
    computed: list[str] = []
    again = register_sequence(ids, imgs.__getitem__, config=FAST, cache=cached_links(path),
                              on_link=lambda lk: computed.append(lk.key))
    assert computed == [] and len(again.links) == len(reg.links)
    # another config hash: everything is recomputed
    other = SequenceConfig(keyframes=False, cycle_checks=False, max_bridge=1)
    register_sequence(ids, imgs.__getitem__, config=other, cache=cached_links(path),
                      on_link=lambda lk: computed.append(lk.key))
    assert len(computed) == len(reg.links)


def test_register_folder_of_plain_images(texture: np.ndarray, tmp_path) -> None:
    from registration.stage import register_folder
    from scenes.images import write_rgb

    ids, imgs, truth = make_sequence(texture, 3)
    folder = tmp_path / "imgs"
    for fid in ids:
        write_rgb(folder / f"{fid}.png", imgs[fid])
    (folder / "notes.txt").write_text("not an image")
    reg, path = register_folder(folder, tmp_path / "out", FAST, progress=False)
    assert path.name == "homographies.json" and reg.frame_ids == tuple(ids)
    lk = reg.consecutive()[0]
    assert lk.result.ok and corner_error_px(lk.result.H_ref_from_cur, true_H(truth, ids[0], ids[1]), W, H) < 0.1
