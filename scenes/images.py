"""Image reading with clear errors (OpenCV returns None on unreadable files)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image

from scenes.errors import DataFormatError, MissingFileError

#: How every reader decodes: the stored pixels, at their stored bit depth, never rotated by
#: EXIF orientation (``IMREAD_UNCHANGED`` already ignores it; the flag makes that explicit
#: for the grey decode, where OpenCV would otherwise rotate).
_UNCHANGED = cv2.IMREAD_UNCHANGED
_GREY = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION


def _decode(path: Path, flags: int) -> NDArray[Any] | None:
    """The one decode of an image file: bytes read by Python (so the read is visible to audit
    hooks and a zero-byte file is a decode failure), then ``cv2.imdecode``; None when
    undecodable. EXIF orientation is never applied (see :func:`ingest.validate.check_image_file`)."""
    data = path.read_bytes()
    if not data:
        return None
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    return None if img is None else np.asarray(img)


def imread_unchanged(path: str | Path) -> NDArray[Any] | None:
    """``cv2.imread(path, IMREAD_UNCHANGED)`` (stored size, stored bit depth, no EXIF
    rotation), with the bytes read by Python; None when undecodable."""
    return _decode(Path(path), _UNCHANGED)


def to_uint8(img: NDArray[Any], path: str | Path | None = None) -> NDArray[np.uint8]:
    """The one bit-depth rule of every reader: samples scaled by their bit depth, never
    stretched per frame (one hot pixel must not change a frame's brightness).

    uint8 is returned as is; uint16 becomes ``round(v / 257)`` (65535 -> 255, so a 16-bit
    export of an 8-bit image reads back exactly); bool becomes 0/255; floating point is
    taken as 0..1 and clipped. Other sample types are refused.
    """
    arr = np.asarray(img)
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.uint16:
        return ((arr.astype(np.uint32) + 128) // 257).astype(np.uint8)
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * np.uint8(255)
    if np.issubdtype(arr.dtype, np.floating):
        return np.rint(np.clip(np.nan_to_num(arr, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
    raise DataFormatError(f"unsupported image sample type {arr.dtype} (expected 8- or 16-bit "
                          "unsigned, or float in 0..1).", path=path,
                          fix="re-export the frame as 8- or 16-bit PNG or JPEG")


def undecodable(path: Path) -> DataFormatError:
    """The one-line error of an image file no reader can decode."""
    return DataFormatError("cannot decode image (corrupt or unsupported format).", path=path,
                           fix="re-export the frame as PNG or JPEG")


def read_rgb(path: str | Path) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB of an image file (grey and RGBA converted), stored orientation,
    bit depth by :func:`to_uint8`."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "image", "check the frames folder and frames.csv")
    img = _decode(path, _UNCHANGED)
    if img is None:
        raise undecodable(path)
    img = to_uint8(img, path)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    code = cv2.COLOR_GRAY2RGB if img.ndim == 2 else cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return np.asarray(cv2.cvtColor(img, code), dtype=np.uint8)


def read_grey(path: str | Path) -> NDArray[np.uint8]:
    """(H, W) uint8 grey of an image file, decoded straight to grey (what registration needs;
    about a third faster than :func:`read_rgb` plus a conversion at 1080p). Same size as
    :func:`read_rgb` and :func:`ingest.validate.check_image_file` (EXIF orientation is not applied) and the
    same bit-depth rule (:func:`to_uint8`)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "image", "check the frames folder and frames.csv")
    img = _decode(path, _GREY)
    if img is None:
        raise undecodable(path)
    img = to_uint8(img, path)
    if img.ndim == 3:  # a decoder that ignored the grey request
        img = img[..., 0] if img.shape[2] == 1 else cv2.cvtColor(
            img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.asarray(img, dtype=np.uint8)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file from its header, without decoding the pixels."""

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except OSError as err:
        raise DataFormatError(f"cannot read the image header ({err}).", path=Path(path),
                              fix="re-export the frame as PNG or JPEG") from None


def write_rgb(path: str | Path, rgb: NDArray[np.uint8]) -> Path:
    """Write (H, W, 3) uint8 RGB (or (H, W) grey) atomically; format from the suffix."""
    from scenes.io import atomic_write_bytes

    path = Path(path)
    arr = np.asarray(rgb)
    bgr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR) if arr.ndim == 3 else arr
    ok, buf = cv2.imencode(path.suffix or ".png", bgr)
    if not ok:
        raise DataFormatError(f"cannot encode image as {path.suffix!r}.", path=path)
    return atomic_write_bytes(path, buf.tobytes())


def one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def wxh(size_hw: tuple[int, int]) -> str:
    """``"WxH"`` text of a (height, width) size."""
    return f"{size_hw[1]}x{size_hw[0]}"
