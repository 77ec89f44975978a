"""Image reading with clear errors (OpenCV returns None on unreadable files)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageFile, UnidentifiedImageError

from scenes.errors import DataFormatError, MissingFileError

_JPEG_MAGIC = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"  # chunk type + its fixed CRC: the last 8 bytes of every PNG
#: How many bytes at the end of a file are read to find the end marker.
_TAIL_BYTES = 4096
#: Bytes some copy tools and cameras pad a file with after its end marker.
_PADDING = b"\x00 \t\r\n"

_FRAME_FIX = "re-copy the frame from the source (this copy is incomplete) or drop it from frames.csv"


def imread_unchanged(path: str | Path) -> NDArray[Any] | None:
    """``cv2.imread(path, IMREAD_UNCHANGED)``, with the bytes read by Python (so the read is
    visible to audit hooks and a zero-byte file is a decode failure); None when undecodable."""
    data = Path(path).read_bytes()
    if not data:
        return None
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    return None if img is None else np.asarray(img)


def read_rgb(path: str | Path) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 RGB of an image file (grey and RGBA converted)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "image", "check the frames folder and frames.csv")
    img = imread_unchanged(path)
    if img is None:
        raise DataFormatError("cannot decode image (corrupt or unsupported format).", path=path,
                              fix="re-export the frame as PNG or JPEG")
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    code = cv2.COLOR_GRAY2RGB if img.ndim == 2 else cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return np.asarray(cv2.cvtColor(img, code), dtype=np.uint8)


def read_grey(path: str | Path) -> NDArray[np.uint8]:
    """(H, W) uint8 grey of an image file, decoded straight to grey (what registration needs;
    about a third faster than :func:`read_rgb` plus a conversion at 1080p)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "image", "check the frames folder and frames.csv")
    data = path.read_bytes()
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE) if data else None
    if img is None:
        raise DataFormatError("cannot decode image (corrupt or unsupported format).", path=path,
                              fix="re-export the frame as PNG or JPEG")
    return np.asarray(img, dtype=np.uint8)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file from its header, without decoding the pixels."""
    from PIL import Image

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


def check_image_file(path: str | Path) -> tuple[int, int]:
    """(height, width) of an image file, refusing empty, undecodable and truncated files.

    JPEG and PNG (recognised by their magic bytes, not the suffix) are checked without
    decoding the pixels: the size comes from the header (Pillow) and completeness from
    the end marker, which must close the file -- JPEG's EOI ``FF D9``, PNG's ``IEND``
    chunk -- after stripping trailing zero bytes and whitespace. Only when the marker is
    missing (a vendor trailer after the image, or long padding) is the file decoded in
    full with Pillow, which then tells a complete image from a truncated one. Other
    formats are decoded in full with :func:`scenes.images.imread_unchanged`.

    Why by hand: neither library refuses a truncated JPEG up front. ``cv2.imread``
    decodes it with the missing rows grey and only a libjpeg warning on stderr, and
    Pillow's ``Image.open`` reads just the header; refusing it needs a full decode
    (``Image.load``, and only while ``ImageFile.LOAD_TRUNCATED_IMAGES`` is off). Reading
    the end marker costs O(1) per file instead of decoding 800 4K frames. A file whose
    pixel data is damaged in the middle but whose end is intact is not detected.

    The size is the stored one, before any EXIF orientation: the pipeline reads frames
    with OpenCV's ``IMREAD_UNCHANGED``, which does not rotate.

    Raises:
        MissingFileError: ``path`` is not a file.
        DataFormatError: empty, undecodable or truncated (naming the file and the fix).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "image", "check the frames folder and frames.csv")
    n_bytes = path.stat().st_size
    if n_bytes == 0:
        raise DataFormatError("empty image file (0 bytes).", path=path, fix=_FRAME_FIX)
    with path.open("rb") as fh:
        head = fh.read(8)
        fh.seek(max(n_bytes - _TAIL_BYTES, 0))
        tail = fh.read()
    if head.startswith(_JPEG_MAGIC):
        return _check_marked(path, n_bytes, tail, "JPEG", _JPEG_EOI, "end-of-image marker FF D9")
    if head.startswith(_PNG_MAGIC):
        return _check_marked(path, n_bytes, tail, "PNG", _PNG_IEND, "IEND chunk")
    return _decode_size(path)


def _check_marked(path: Path, n_bytes: int, tail: bytes, fmt: str, marker: bytes,
                  marker_name: str) -> tuple[int, int]:
    has_marker = tail.rstrip(_PADDING).endswith(marker)

    def truncated(why: str) -> DataFormatError:
        return DataFormatError(
            f"truncated {fmt} ({n_bytes} bytes): it does not end with the {marker_name} "
            f"(last bytes {tail[-8:].hex(' ')}) and does not decode ({why}).",
            path=path, fix=_FRAME_FIX)

    try:
        with Image.open(path) as img:
            width, height = img.size
            if not has_marker:  # a trailer after the image, or a truncated file: decode
                if ImageFile.LOAD_TRUNCATED_IMAGES:  # Pillow told to pad: it cannot tell
                    raise OSError("ImageFile.LOAD_TRUNCATED_IMAGES is set, so Pillow pads "
                                  "missing data")
                img.load()
    except Image.DecompressionBombError:  # huge but maybe fine: let OpenCV decide
        return _decode_size(path)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        if has_marker:
            raise DataFormatError(f"cannot decode the {fmt} header ({one_line(err)}).",
                                  path=path, fix="re-export the frame as PNG or JPEG") from None
        raise truncated(f"Pillow: {one_line(err)}") from None
    # Pillow may decode what the pipeline's reader refuses (OpenCV wants PNG's IEND chunk)
    if not has_marker and imread_unchanged(path) is None:
        raise truncated("OpenCV cannot decode it")
    return height, width


def _decode_size(path: Path) -> tuple[int, int]:
    img = imread_unchanged(path)
    if img is None:
        raise DataFormatError("cannot decode image (corrupt or unsupported format).", path=path,
                              fix="re-export the frame as PNG or JPEG")
    return int(img.shape[0]), int(img.shape[1])


def one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def wxh(size_hw: tuple[int, int]) -> str:
    """``"WxH"`` text of a (height, width) size."""
    return f"{size_hw[1]}x{size_hw[0]}"
