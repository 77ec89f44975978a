"""One image, one reading: every reader agrees on orientation and bit depth (issue 29, item 9).

The rule: sizes and pixels are the stored ones -- EXIF orientation is never applied -- and
16-bit samples are scaled by their bit depth (``round(v / 257)``, 65535 -> 255), never
stretched min-max per frame.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ingest.validate import check_image_file
from registration.store import open_sequence
from scenes.images import read_grey, read_rgb


def _rotated_jpeg(path: Path) -> Path:
    """A 480x270 (WxH) JPEG whose EXIF says "rotate 90 degrees clockwise to display"."""
    rgb = np.zeros((270, 480, 3), dtype=np.uint8)
    rgb[:, :240] = (200, 60, 30)  # left half red-ish, so a rotation would move it
    img = Image.fromarray(rgb)
    exif = Image.Exif()
    exif[0x0112] = 6
    img.save(path, exif=exif, quality=95)
    with Image.open(path) as check:  # the tag really is in the file
        assert check.getexif().get(0x0112) == 6
    return path


def test_exif_rotated_jpeg_has_one_size_for_every_reader(tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    seq.mkdir()
    a = _rotated_jpeg(seq / "a.jpg")
    _rotated_jpeg(seq / "b.jpg")

    assert check_image_file(a) == (270, 480)  # the validator: (height, width), stored
    assert read_rgb(a).shape == (270, 480, 3)
    assert read_grey(a).shape == (270, 480)
    src = open_sequence(seq)  # what registration reads through
    assert src.load_grey("a").shape == (270, 480)
    assert src.load("a").shape == (270, 480, 3)
    assert src.size("a") == (480, 270)  # (width, height) from the header
    # Same pixels, not just the same shape: grey is the grey of the RGB reading (the JPEG
    # decoder's straight-to-grey path differs by a few levels at the chroma edge only).
    grey, grey_of_rgb = read_grey(a).astype(int), cv2.cvtColor(read_rgb(a), cv2.COLOR_RGB2GRAY).astype(int)
    assert np.abs(grey - grey_of_rgb).mean() < 0.5
    assert grey[:, :200].min() > 80 and grey[:, 280:].max() < 10  # left half bright: not rotated


def _png16(path: Path, img: np.ndarray) -> Path:
    assert img.dtype == np.uint16
    ok, buf = cv2.imencode(".png", img)
    assert ok
    path.write_bytes(buf.tobytes())
    return path


def test_16bit_png_is_scaled_by_bit_depth_not_min_max(tmp_path: Path) -> None:
    grey16 = np.full((40, 60), 257 * 100, dtype=np.uint16)  # exactly 100 in 8 bits
    grey16[10, :] = 257 * 37 + 200  # 37.78 -> 38 (a plain >> 8 would give 37)
    grey16[20, 30] = 65535  # one hot pixel
    p = _png16(tmp_path / "g16.png", grey16)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw is not None and raw.dtype == np.uint16

    expect = np.full((40, 60), 100, dtype=np.uint8)
    expect[10, :] = 38
    expect[20, 30] = 255
    grey = read_grey(p)
    rgb = read_rgb(p)
    assert grey.dtype == np.uint8 and rgb.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(rgb[..., c], expect)
    np.testing.assert_array_equal(grey, expect)

    # The hot pixel does not change the rest of the frame: same reading without it.
    cold = grey16.copy()
    cold[20, 30] = 257 * 100
    q = _png16(tmp_path / "cold.png", cold)
    mask = np.ones((40, 60), dtype=bool)
    mask[20, 30] = False
    np.testing.assert_array_equal(read_grey(q)[mask], grey[mask])
    np.testing.assert_array_equal(read_rgb(q)[mask], rgb[mask])


def test_16bit_colour_png_reads_per_channel_by_bit_depth(tmp_path: Path) -> None:
    bgr16 = np.zeros((8, 8, 3), dtype=np.uint16)
    bgr16[..., 0] = 257 * 10   # blue
    bgr16[..., 1] = 257 * 20   # green
    bgr16[..., 2] = 257 * 200  # red
    bgr16[0, 0] = 65535
    p = _png16(tmp_path / "c16.png", bgr16)
    rgb = read_rgb(p)
    assert tuple(rgb[4, 4]) == (200, 20, 10)
    assert tuple(rgb[0, 0]) == (255, 255, 255)
    grey = read_grey(p)
    expect = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    assert np.abs(grey.astype(int) - expect.astype(int)).max() <= 1


def test_to_uint8_is_the_one_rule() -> None:
    from scenes.images import to_uint8

    np.testing.assert_array_equal(to_uint8(np.array([0, 128, 129, 257, 65535], dtype=np.uint16)),
                                  np.array([0, 0, 1, 1, 255], dtype=np.uint8))
    u8 = np.array([0, 7, 255], dtype=np.uint8)
    assert to_uint8(u8) is u8
    np.testing.assert_array_equal(to_uint8(np.array([0.0, 0.5, 1.0, 2.0], dtype=np.float32)),
                                  np.array([0, 128, 255, 255], dtype=np.uint8))
