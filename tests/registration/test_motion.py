"""Motion model per pair from photo metadata: read_attitude and pair_model."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from registration.chain import register_sequence
from registration.config import SequenceConfig
from registration.motion import Attitude, pair_model, read_attitude
from tests._paths import REALDATA
from tests.registration.test_chain import make_sequence


def _jpeg_with_xmp(path: Path, xmp: str, image: np.ndarray | None = None) -> Path:
    """A JPEG (``image``, default a small grey square) whose APP1 segment carries ``xmp``
    (as cameras write it)."""
    img = np.full((16, 16, 3), 128, np.uint8) if image is None else image
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + xmp.encode()
    app1 = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    data = buf.tobytes()
    path.write_bytes(data[:2] + app1 + data[2:])
    return path


DJI = ('<x:xmpmeta><rdf:Description drone-dji:GimbalRollDegree="+0.00" drone-dji:GimbalYawDegree="+45.00" '
       'drone-dji:GimbalPitchDegree="{pitch}"/></x:xmpmeta>')
SENSEFLY = ("<x:xmpmeta><rdf:Description><sensefly:PitchAngle>{pitch}</sensefly:PitchAngle>"
            "<sensefly:RollAngle>{roll}</sensefly:RollAngle></rdf:Description></x:xmpmeta>")


def test_read_attitude_dji_gimbal_and_sensefly(tmp_path: Path) -> None:
    a = read_attitude(_jpeg_with_xmp(tmp_path / "dji.jpg", DJI.format(pitch="-89.90")))
    assert a is not None and a.source == "dji-gimbal"
    assert a.pitch_deg == pytest.approx(0.1) and a.roll_deg == 0.0
    b = read_attitude(_jpeg_with_xmp(tmp_path / "sf.jpg", SENSEFLY.format(pitch="8.6875", roll="-2.1117")))
    assert b == Attitude(8.6875, -2.1117, "sensefly")
    plain = tmp_path / "plain.jpg"
    cv2.imwrite(str(plain), np.zeros((8, 8, 3), np.uint8))
    assert read_attitude(plain) is None
    assert read_attitude(tmp_path / "missing.jpg") is None


def test_pair_model_from_attitudes() -> None:
    gimbal = Attitude(0.1, 0.0, "dji-gimbal")
    model, why = pair_model(gimbal, Attitude(0.0, 0.0, "dji-gimbal"), 0.5)
    assert model == "affine" and "pitch 0.10 deg" in why
    model, why = pair_model(Attitude(0.7, -3.4, "sensefly"), Attitude(8.7, -2.1, "sensefly"), 0.5)
    assert model == "homography" and "pitch 8.00 deg" in why and "> 0.5" in why
    # the same oblique attitude in both frames: level flight moves the camera out of its
    # image plane, so the homography has perspective terms
    oblique = Attitude(30.0, 0.0, "dji-gimbal")
    model, why = pair_model(oblique, oblique, 0.5)
    assert model == "homography" and "tilt from nadir 30.00 deg" in why
    assert pair_model(gimbal, None, 0.5)[0] == "homography"
    assert pair_model(None, None, 0.5) == ("homography", "no camera attitude in the photos' metadata")


def test_sequence_chooses_the_model_per_pair(texture: np.ndarray) -> None:
    ids, imgs, _ = make_sequence(texture, 4)
    att = {ids[0]: Attitude(0.0, 0.0, "dji-gimbal"), ids[1]: Attitude(0.1, 0.0, "dji-gimbal"),
           ids[2]: Attitude(0.3, 4.0, "dji-gimbal")}  # ids[3]: no metadata
    cfg = SequenceConfig(keyframes=False, cycle_checks=False)
    reg = register_sequence(ids, imgs.__getitem__, config=cfg, attitude=att.get)
    links = reg.consecutive()
    assert [("+affine" in lk.result.method) for lk in links] == [True, False, False]
    assert all(lk.result.ok for lk in links)
    assert "affine" in links[0].result.details["motion_model"]
    assert "> 0.5" in links[1].result.details["motion_model"]
    assert "no camera attitude" in links[2].result.details["motion_model"]
    # switched off: the pair config's model everywhere, nothing recorded
    off = register_sequence(ids, imgs.__getitem__, config=SequenceConfig(keyframes=False, cycle_checks=False,
                                                                         auto_motion_model=False),
                            attitude=att.get)
    assert all("+affine" not in lk.result.method and "motion_model" not in lk.result.details
               for lk in off.consecutive())


def test_udav_register_picks_affine_for_gimbal_photos(texture: np.ndarray, tmp_path: Path, capsys) -> None:
    from pipeline.cli import main

    ids, imgs, _ = make_sequence(texture, 3)
    folder = tmp_path / "photos"
    folder.mkdir()
    for fid in ids:
        _jpeg_with_xmp(folder / f"{fid}.jpg", DJI.format(pitch="-90.00"), imgs[fid])
    args = ["register", "--sequence", str(folder), "--quiet", "--no-keyframes", "--no-cycle-checks"]
    assert main([*args, "--out", str(tmp_path / "auto")]) == 0
    assert "motion model: 2 affine registrations" in capsys.readouterr().out
    doc = json.loads((tmp_path / "auto" / "homographies.json").read_text())
    assert [p["status"] for p in doc["pairs"]] == ["ok", "ok"]
    assert all("+affine" in p["method"] and "pitch 0.00 deg" in p["details"]["motion_model"] for p in doc["pairs"])
    assert all(p["H_ref_from_cur"][2] == [0.0, 0.0, 1.0] for p in doc["pairs"])
    assert main([*args, "--out", str(tmp_path / "forced"), "--model", "homography"]) == 0
    doc = json.loads((tmp_path / "forced" / "homographies.json").read_text())
    assert all("+affine" not in p["method"] and "motion_model" not in p["details"] for p in doc["pairs"])


def _real(name: str) -> list[Path]:
    folder = REALDATA / name / "images"
    if not folder.is_dir():
        pytest.skip(f"real data not present: {folder}")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))


def test_real_photos_give_affine_for_the_gimbal_and_homography_for_the_fixed_wing() -> None:
    dji = [read_attitude(p) for p in _real("drone_dataset_brighton_beach")]
    assert all(a is not None and a.source == "dji-gimbal" for a in dji)
    assert all(pair_model(a, b, 0.5)[0] == "affine" for a, b in zip(dji, dji[1:], strict=False))
    ebee = [read_attitude(p) for p in _real("odm_data_seneca")]
    assert all(a is not None and a.source == "sensefly" for a in ebee)
    assert all(pair_model(a, b, 0.5)[0] == "homography" for a, b in zip(ebee, ebee[1:], strict=False))
