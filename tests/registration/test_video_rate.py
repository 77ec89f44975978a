"""Registration at video rate: coarse-to-fine accuracy, the streaming pass with read-ahead,
skipped links and their reasons, the motion guess, and the O(1) link log with resume."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from registration import PairStatus, RegistrationConfig, corner_error_px, register_pair
from registration.chain import register_sequence
from registration.config import SequenceConfig
from registration.features import prepare
from registration.pairwise import register_prepared
from registration.refine import local_distortion, spread_points
from scenes.images import write_rgb
from tests.registration.conftest import similarity
from tests.registration.test_chain import H as FH
from tests.registration.test_chain import W as FW
from tests.registration.test_chain import make_sequence, true_H

ROOT = Path(__file__).resolve().parents[2]


def big_pair(texture: np.ndarray, H: np.ndarray, size: tuple[int, int] = (1920, 1080)
             ) -> tuple[np.ndarray, np.ndarray]:
    """A 1080p reference view of the (upscaled) texture and a current view with cur(x) = ref(H x)."""
    tex = cv2.resize(texture, (2400, 1800), interpolation=cv2.INTER_CUBIC)
    T = np.array([[1, 0, 200.0], [0, 1, 300.0], [0, 0, 1]])
    ref = cv2.warpPerspective(tex, T, size, flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    cur = cv2.warpPerspective(tex, T @ H, size, flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
    return ref, cur


@pytest.mark.parametrize("angle,scale,persp", [(0.3, 1.0, (0.0, 0.0)), (4.0, 1.03, (1e-5, -1e-5))])
def test_coarse_to_fine_is_subpixel_at_1080p(texture: np.ndarray, angle: float, scale: float,
                                             persp: tuple[float, float]) -> None:
    # detection and matching at 800 px, LK refinement at 1920: the bound is 0.3 px
    H = similarity(angle, scale, 35.0, -20.0, (960, 540), persp)
    ref, cur = big_pair(texture, H)
    res = register_pair(ref, cur)
    assert res.ok, res.reason
    assert res.working_scale == pytest.approx(800 / 1920)
    assert res.details["refine"] == "accepted" and res.details["lk_tracked"] >= 100
    assert corner_error_px(res.H_ref_from_cur, H, 1920, 1080) < 0.1
    # without refinement the working-scale estimate is measurably worse
    raw = register_pair(ref, cur, config=RegistrationConfig(refine="none"))
    assert corner_error_px(raw.H_ref_from_cur, H, 1920, 1080) > corner_error_px(res.H_ref_from_cur, H, 1920, 1080)


def test_lk_and_ecc_agree_and_the_prewarp_follows_the_distortion(texture: np.ndarray) -> None:
    H = similarity(3.0, 1.02, 20.0, 10.0, (960, 540))
    ref, cur = big_pair(texture, H)
    lk = register_pair(ref, cur)
    ecc = register_pair(ref, cur, config=RegistrationConfig(refine="ecc"))
    assert lk.ok and ecc.ok and ecc.details["ecc"] == "accepted"
    assert corner_error_px(lk.H_ref_from_cur, ecc.H_ref_from_cur, 1920, 1080) < 0.1
    assert lk.details.get("lk_prewarp") is True  # 3 degrees: the frame is warped before LK
    assert local_distortion(np.eye(3), (1920, 1080)) == 0.0
    assert local_distortion(similarity(1.0, 1.0, 5, 5, (0, 0)), (100, 100)) == pytest.approx(np.sin(np.deg2rad(1.0)))


def test_spread_points_takes_every_cell_before_a_second_point() -> None:
    pts = np.array([[5, 5], [6, 6], [7, 7], [95, 95], [96, 96], [50, 5]], np.float32)
    pick = spread_points(pts, 3, (100, 100), cells=2)
    assert sorted(pick.tolist()) == [0, 3, 5]  # one per occupied cell, the earlier (stronger) first
    assert spread_points(pts, 10, (100, 100)).tolist() == list(range(6))


def test_match_subset_first_then_all(texture: np.ndarray) -> None:
    H = similarity(2.0, 1.0, 30.0, 15.0, (960, 540))
    ref, cur = big_pair(texture, H)
    quick = register_pair(ref, cur)
    assert quick.ok and quick.details["keypoints_matched"] == RegistrationConfig().match_subset
    assert "subset_attempt" not in quick.details
    full = register_pair(ref, cur, config=RegistrationConfig(match_subset=0))
    assert full.ok and "keypoints_matched" not in full.details
    assert corner_error_px(quick.H_ref_from_cur, full.H_ref_from_cur, 1920, 1080) < 0.1


def test_a_motion_guess_never_makes_noise_register(texture: np.ndarray) -> None:
    # matches confined around a guess reach ~15 % inliers by chance; the guess must not
    # turn an unrelated frame into a weak or ok pair
    ids, imgs, truth = make_sequence(texture, 3)
    cfg = RegistrationConfig()
    a = prepare(imgs[ids[0]], None, cfg)
    noise = prepare(np.random.default_rng(3).integers(0, 256, imgs[ids[1]].shape, dtype=np.uint8), None, cfg)
    b = prepare(imgs[ids[1]], None, cfg)
    assert not isinstance(a, str) and not isinstance(noise, str) and not isinstance(b, str)
    guess = true_H(truth, ids[0], ids[1])
    bad = register_prepared(a, noise, cfg, H_guess=guess)
    assert bad.status == PairStatus.FAILED and bad.reason
    good = register_prepared(a, b, cfg, H_guess=guess)
    assert good.ok and good.details["prior"] == "used"
    assert corner_error_px(good.H_ref_from_cur, guess, FW, FH) < 0.1


def test_streaming_pass_skips_redundant_links_and_says_why(texture: np.ndarray) -> None:
    ids, imgs, truth = make_sequence(texture, 12, step=12.0)
    reg = register_sequence(ids, imgs.__getitem__, config=SequenceConfig())
    kinds = [lk.kind for lk in reg.links]
    assert kinds.count("consecutive") == 11
    skipped = reg.skipped
    assert any(k.startswith("skip2: spanned") for k in skipped) and any(k.startswith("keyframe:") for k in skipped)
    assert kinds.count("skip2") + sum(v for k, v in skipped.items() if k.startswith("skip2")) == 10
    # the drift sample is still measured, every cycle_check_every-th triple
    chain = reg.chain_of(ids[0])
    assert chain is not None and chain.drift_px is not None and chain.drift_px < 0.2
    summary = reg.to_json()["summary"]
    assert summary["skipped_links"] == skipped
    for k in (5, 11):
        c = reg.H_between(ids[0], ids[k])
        assert c is not None and corner_error_px(c.H_ref_from_cur, true_H(truth, ids[0], ids[k]), FW, FH) < 0.3
    # every link on: nothing skipped, and the same chained answer
    every = register_sequence(ids, imgs.__getitem__,
                              config=SequenceConfig(keyframe_stride=1, cycle_check_every=1))
    assert not every.skipped and [lk.kind for lk in every.links].count("skip2") == 10
    a, b = reg.H_between(ids[0], ids[11]), every.H_between(ids[0], ids[11])
    assert a is not None and b is not None
    assert corner_error_px(a.H_ref_from_cur, b.H_ref_from_cur, FW, FH) < 0.2


def test_read_ahead_changes_nothing(texture: np.ndarray) -> None:
    ids, imgs, _ = make_sequence(texture, 7, step=20.0)
    with_workers = register_sequence(ids, imgs.__getitem__, config=SequenceConfig())
    serial = register_sequence(ids, imgs.__getitem__, config=SequenceConfig(prefetch=0))
    assert [lk.key for lk in with_workers.links] == [lk.key for lk in serial.links]
    for x, y in zip(with_workers.links, serial.links, strict=True):
        assert x.result.status == y.result.status
        if x.result.usable:
            np.testing.assert_allclose(x.result.H_ref_from_cur, y.result.H_ref_from_cur, atol=1e-6)


def test_an_unreadable_frame_in_the_read_ahead_is_a_failed_pair(texture: np.ndarray) -> None:
    from scenes.errors import DataFormatError

    ids, imgs, _ = make_sequence(texture, 5)

    def load(fid: str) -> np.ndarray:
        if fid == ids[2]:
            raise DataFormatError("cannot decode image (corrupt).", path=f"frames/{fid}.jpg")
        return imgs[fid]

    reg = register_sequence(ids, load, config=SequenceConfig())
    by = {(lk.ref, lk.cur, lk.kind): lk.result for lk in reg.links}
    assert by[(ids[1], ids[2], "consecutive")].status == PairStatus.FAILED
    assert "cannot decode" in by[(ids[1], ids[2], "consecutive")].reason
    assert by[(ids[1], ids[3], "bridge")].ok


def _write_folder(texture: np.ndarray, folder: Path, n: int) -> list[str]:
    ids, imgs, _ = make_sequence(texture, n, step=15.0)
    for fid in ids:
        write_rgb(folder / f"{fid}.png", imgs[fid])
    return ids


def test_link_log_is_appended_then_compacted(texture: np.ndarray, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import registration.store as store
    from registration.stage import register_folder
    from registration.store import HOMOGRAPHIES, LINK_LOG, cached_links

    _write_folder(texture, tmp_path / "imgs", 6)
    out = tmp_path / "out"
    seen: list[int] = []
    original = store.LinkLog.append

    def spy(self: store.LinkLog, link) -> None:  # type: ignore[no-untyped-def]
        original(self, link)
        seen.append(sum(1 for _ in self.path.open()))  # one more line per link, nothing rewritten

    monkeypatch.setattr(store.LinkLog, "append", spy)
    reg, path = register_folder(tmp_path / "imgs", out, SequenceConfig(), progress=False)
    monkeypatch.undo()
    assert seen == list(range(1, len(reg.links) + 1))
    assert path == out / HOMOGRAPHIES and not (out / LINK_LOG).exists()
    doc = json.loads(path.read_text())
    assert doc["summary"]["skipped_links"] == reg.skipped
    assert len(cached_links(out)) == len(reg.links)


def test_killed_registration_resumes_from_the_log(texture: np.ndarray, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from registration.stage import register_folder
    from registration.store import HOMOGRAPHIES, LINK_LOG, cached_links

    _write_folder(texture, tmp_path / "imgs", 8)
    out = tmp_path / "out"
    # a child registers and is killed (SIGKILL) once it has logged a few links
    child = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        import registration.store as store
        from registration.config import SequenceConfig
        from registration.stage import register_folder
        original = store.LinkLog.append
        def append(self, link):
            original(self, link)
            if self.appended == 4:
                with self.path.open("a") as fh:
                    fh.write('{{"ref_frame": "f0')  # a torn line, as a kill mid-write leaves
                os.kill(os.getpid(), signal.SIGKILL)
        store.LinkLog.append = append
        register_folder({str(tmp_path / "imgs")!r}, {str(out)!r}, SequenceConfig(), progress=False)
    """)
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert (out / LINK_LOG).is_file() and not (out / HOMOGRAPHIES).exists()
    assert len(cached_links(out)) == 4  # the torn line is cut, the four whole links are kept
    computed: list[str] = []
    import registration.store as store

    original = store.LinkLog.append

    def count(self: store.LinkLog, link) -> None:  # type: ignore[no-untyped-def]
        computed.append(link.key)
        original(self, link)

    monkeypatch.setattr(store.LinkLog, "append", count)
    resumed, _ = register_folder(tmp_path / "imgs", out, SequenceConfig(), progress=False)
    monkeypatch.undo()
    fresh, _ = register_folder(tmp_path / "imgs", tmp_path / "fresh", SequenceConfig(), progress=False)
    assert len(computed) == len(fresh.links) - 4
    assert [lk.key for lk in resumed.links] == [lk.key for lk in fresh.links]
    assert resumed.meta["reused_links"] == 4
    for x, y in zip(resumed.links, fresh.links, strict=True):
        assert x.result.status == y.result.status


def test_resume_reads_sizes_from_headers_not_pixels(texture: np.ndarray, tmp_path: Path) -> None:
    from registration.stage import register_folder
    from registration.store import open_sequence

    _write_folder(texture, tmp_path / "imgs", 4)
    register_folder(tmp_path / "imgs", tmp_path / "out", SequenceConfig(), progress=False)
    src = open_sequence(tmp_path / "imgs")
    decoded: list[str] = []

    def load(fid: str) -> np.ndarray:
        decoded.append(fid)
        return src.load_grey(fid)

    from registration.store import cached_links

    again = register_sequence(src.frame_ids, load, config=SequenceConfig(), cache=cached_links(tmp_path / "out"),
                              size=src.size)
    assert decoded == [] and set(again.frame_sizes) == set(src.frame_ids)


def test_gpu_device_choice_is_validated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The matcher's device is one of auto / cpu / cuda, refused otherwise where a user sets it
    (a `udav register --config` file, key pair.device), and auto resolves to CUDA exactly when
    torch sees a GPU."""
    import torch

    from registration.features import torch_device
    from scenes.config import load_config
    from scenes.errors import ConfigError

    for choice in ("auto", "cpu", "cuda"):
        (tmp_path / "ok.yaml").write_text(f"pair: {{device: {choice}}}\n")
        assert load_config(SequenceConfig, tmp_path / "ok.yaml").pair.device == choice
    for bad in ("gpu", "cuda0", "", "CPU"):
        (tmp_path / "bad.yaml").write_text(f"pair: {{device: '{bad}'}}\n")
        with pytest.raises(ConfigError) as err:
            load_config(SequenceConfig, tmp_path / "bad.yaml")
        msg = str(err.value)
        assert "pair.device" in msg and all(c in msg for c in ("'auto'", "'cpu'", "'cuda'")), msg
    assert torch_device("cpu") == "cpu" and torch_device("cuda") == "cuda"
    torch_device.cache_clear()
    try:
        for sees_gpu, want in ((True, "cuda"), (False, "cpu")):
            monkeypatch.setattr(torch.cuda, "is_available", lambda sees_gpu=sees_gpu: sees_gpu)
            torch_device.cache_clear()
            assert torch_device("auto") == want
            assert torch_device("cpu") == "cpu"  # an explicit choice is never overridden
    finally:
        monkeypatch.undo()
        torch_device.cache_clear()


def test_match_subset_is_validated() -> None:
    from scenes.errors import ConfigError

    with pytest.raises(ConfigError, match="match_subset"):
        dataclasses.replace(RegistrationConfig(), match_subset=-1)
