"""Up-front validation of a flight folder's inputs (images, camera size, PathGuides, labels).

:func:`read_flight` checks the *files* (schemas, ids, paths); :func:`validate_flight`
checks what they *say* about one another before minutes of registration are spent:
every frame decodes and is complete, all frames share one size, that size matches
``flight.json``'s ``camera``, every PathGuide and every LabelMe shape touches the image,
no PathGuide starts at its target, every ``ugv.csv`` position lies inside its frame, and
every label maps to a class. :func:`check_split_inputs` checks what a *run* needs on top
(an ingested flight may have no PathGuides yet): at least two annotated frames, and the run
config's ``n_test_frames`` at most their number. Each problem raises one
:class:`~scenes.errors.DataFormatError` naming the file, the bad value, what was
expected and the fix (``udav run --dry-run`` prints it on one line).

Image extent: pixel (col, row) covers ``[col - 0.5, col + 0.5] x [row - 0.5, row + 0.5]``
(docs/ARCHITECTURE.md), so a W x H frame covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. A PathGuide or
shape that reaches outside is legitimate (it is clipped); only one lying *entirely*
outside is an error.
"""

from __future__ import annotations

import difflib
import json
import re
import sys
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from numpy.typing import NDArray
from PIL import Image, ImageFile, UnidentifiedImageError
from tqdm import tqdm

from scenes.errors import ConfigError, DataFormatError, MissingFileError
from scenes.flight import FlightData
from scenes.images import imread_unchanged, one_line, undecodable, wxh
from scenes.labelme import LabelMeDoc, Shape, read_labelme

__all__ = ["FlightReport", "check_image_file", "check_split_inputs", "polyline_outside",
           "shape_outside", "validate_flight"]



_JPEG_MAGIC = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"  # chunk type + its fixed CRC: the last 8 bytes of every PNG
#: How many bytes at the end of a file are read to find the end marker.
_TAIL_BYTES = 4096
#: Bytes some copy tools and cameras pad a file with after its end marker.
_PADDING = b"\x00 \t\r\n"

_FRAME_FIX = "re-copy the frame from the source (this copy is incomplete) or drop it from frames.csv"


@dataclass(frozen=True)
class FlightReport:
    """What :func:`validate_flight` found in a flight that passed.

    Attributes:
        n_frames: frames in ``frames.csv``.
        frame_size: (height, width) pixels shared by every frame.
        n_labels: LabelMe files checked.
        n_pathguides: PathGuides checked (all frames).
        notes: one-line remarks that are not errors (e.g. labels ignored by
            ``unknown_labels: ignore``, PathGuides clipped at the border).
    """

    n_frames: int
    frame_size: tuple[int, int]
    n_labels: int
    n_pathguides: int
    notes: tuple[str, ...] = ()


# ------------------------------------------------------------------------------ images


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

    The size is the stored one, before any EXIF orientation: no reader of the pipeline
    rotates (:func:`read_rgb`, :func:`read_grey` and :func:`imread_unchanged` all decode
    through ``_decode`` with EXIF orientation ignored), so this is the size every stage sees.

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
        raise undecodable(path)
    return int(img.shape[0]), int(img.shape[1])


# ------------------------------------------------------------------------------ geometry


def _image_box(frame_size: tuple[int, int]) -> shapely.Polygon:
    h, w = frame_size
    return shapely.box(-0.5, -0.5, w - 0.5, h - 0.5)


def _any_inside(xy: NDArray[np.float64], frame_size: tuple[int, int], *, strict: bool) -> bool:
    h, w = frame_size
    lo, hi = np.array([-0.5, -0.5]), np.array([w - 0.5, h - 0.5])
    inside = (xy > lo) & (xy < hi) if strict else (xy >= lo) & (xy <= hi)
    return bool(np.any(inside.all(axis=1)))


def _polyline_outside(xy: NDArray[np.float64], frame_size: tuple[int, int]) -> bool:
    """True when no point of the polyline (vertices and segments) lies in the image."""
    if _any_inside(xy, frame_size, strict=False):
        return False
    if len(xy) < 2 or np.all(xy == xy[0]):
        return True
    return not bool(shapely.LineString(xy).intersects(_image_box(frame_size)))


def _shape_outside(shape: Shape, frame_size: tuple[int, int]) -> bool:
    """True when the shape's geometry lies entirely outside the image.

    Polygons (and rectangles) must overlap the image with positive area, a zero-area
    polygon or a line must touch it, a circle's disc must overlap it, a point must lie
    in it, a mask patch (placed as :func:`scenes.labelme.rasterize` places it) must
    overlap the pixel grid.
    """
    pts = shape.points
    st = shape.shape_type
    h, w = frame_size
    if st == "mask":
        assert shape.mask is not None  # guaranteed by Shape validation
        x1, y1 = (int(v) for v in np.rint(pts[0]))
        ph, pw = shape.mask.shape
        return not (x1 < w and x1 + pw > 0 and y1 < h and y1 + ph > 0)
    if st in ("point", "points"):
        return not _any_inside(pts, frame_size, strict=False)
    if st in ("line", "linestrip"):
        return _polyline_outside(pts, frame_size)
    if st == "circle":
        r = float(np.hypot(*(pts[1] - pts[0])))
        return bool(_image_box(frame_size).distance(shapely.Point(pts[0])) >= max(r, 1e-9))
    # polygon, rectangle, oriented_rectangle
    if _any_inside(pts, frame_size, strict=True):
        return False
    if st == "rectangle" and len(pts) == 2:
        (x0, y0), (x1b, y1b) = pts
        pts = np.array([[x0, y0], [x1b, y0], [x1b, y1b], [x0, y1b]])
    poly = shapely.Polygon(pts)
    if not poly.is_valid:
        poly = shapely.make_valid(poly, method="structure", keep_collapsed=False)
    if poly.is_empty or poly.area == 0:
        return _polyline_outside(np.vstack([pts, pts[:1]]), frame_size)
    return bool(poly.intersection(_image_box(frame_size)).area == 0)


def polyline_outside(xy: NDArray[np.float64], frame_size: tuple[int, int]) -> bool:
    """True when no point of the (N, 2) x/y px polyline lies in a frame of ``frame_size``
    (height, width): the rule :func:`validate_flight` applies to PathGuides."""
    return _polyline_outside(np.asarray(xy, dtype=np.float64).reshape(-1, 2), frame_size)


def shape_outside(shape: Shape, frame_size: tuple[int, int]) -> bool:
    """True when a LabelMe shape lies entirely outside a frame of ``frame_size`` (height,
    width): the rule :func:`validate_flight` applies to label files."""
    return _shape_outside(shape, frame_size)


def _bbox_text(xy: NDArray[np.float64]) -> str:
    (x0, y0), (x1, y1) = xy.min(axis=0), xy.max(axis=0)
    return f"x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} px"


def _extent_text(frame_size: tuple[int, int]) -> str:
    h, w = frame_size
    return f"the {w}x{h} (WxH) frame covers x -0.5..{w - 0.5:g}, y -0.5..{h - 0.5:g}"


# ------------------------------------------------------------------------------ flight


def validate_flight(
    fd: FlightData,
    *,
    class_names: Sequence[str] | None = None,
    label_mapping: Mapping[str, str | None] | None = None,
    unknown_labels: str = "error",
    progress: bool = False,
) -> FlightReport:
    """Check a read flight's inputs against one another; raise on the first problem.

    Checks, in order:

    1. every frame file with :func:`check_image_file` (empty, undecodable, truncated);
    2. all frames share one size (the odd frame is named against the most common size);
    3. that size equals ``flight.json``'s ``camera.width`` / ``camera.height`` when given;
    4. every PathGuide touches the image (one entirely outside names ``pathguides.json``,
       the frame, the index, its bounding box and the image size) and its start differs
       from its target (u_i divides by the start-target distance);
    4b. every ``ugv.csv`` position lies inside its frame's extent;
    5. every LabelMe file of ``fd.labels`` reads (:func:`scenes.labelme.read_labelme`),
       its imageWidth/imageHeight equal the frames' size, and none of its shapes lies
       entirely outside the image;
    6. with ``class_names``: every label, after ``label_mapping``, is a class.

    Args:
        fd: the flight, from :func:`scenes.flight.read_flight`.
        class_names: the classes a label may name (``costs.classes``); None skips check 6.
        label_mapping: label renames applied first (``costs.label_mapping``); a value of
            None drops the label (e.g. ``{"ugv": None}``). None: no renames.
        unknown_labels: ``costs.unknown_labels``: "error" refuses a label that is not a
            class, "ignore" only counts such shapes in the report's notes.
        progress: show a tqdm progress bar (stderr) over the frames.

    Returns:
        A :class:`FlightReport` of what passed.

    Raises:
        DataFormatError: the first problem, on one line (file, value, expectation, fix).
        MissingFileError: a frame or label image disappeared since ``read_flight``.
    """
    if unknown_labels not in ("error", "ignore"):
        raise ConfigError(f"{unknown_labels!r} is not 'error' or 'ignore'.",
                          key="costs.unknown_labels")
    frames = list(fd.sequence.frames)
    if not frames:
        raise DataFormatError(f"flight {fd.name!r} has no frames.", path=fd.root / "frames.csv",
                              fix="add one row per UAV frame")

    sizes: dict[str, tuple[int, int]] = {}
    with tqdm(frames, desc=f"validate {fd.name}", unit="frame", leave=False, disable=not progress,
              file=sys.stderr) as bar:
        for frame in bar:
            sizes[frame.frame_id] = check_image_file(frame.path)
    frame_size = _common_size(fd, sizes)
    _check_camera(fd, frame_size, frames[0].path)

    notes: list[str] = []
    n_guides, n_clipped = _check_pathguides(fd, frame_size)
    _check_ugv(fd, frame_size)
    if n_clipped:
        notes.append(f"{n_clipped} of {n_guides} PathGuides reach outside the image (clipped).")

    names = None if class_names is None else tuple(class_names)
    mapping = dict(label_mapping or {})
    ignored: Counter[str] = Counter()
    for fid, label_path in fd.labels.items():
        doc = read_labelme(label_path, fd.root)
        _check_label_doc(doc, fid, frame_size)
        if names is not None:
            ignored.update(_check_label_names(doc, names, mapping, unknown_labels))
    if ignored:
        listed = ", ".join(f"{k!r} ({n})" for k, n in sorted(ignored.items()))
        notes.append(f"{sum(ignored.values())} shapes with labels that are not classes are "
                     f"ignored (costs.unknown_labels: ignore): {listed}.")
    return FlightReport(len(frames), frame_size, len(fd.labels), n_guides, tuple(notes))


def _common_size(fd: FlightData, sizes: Mapping[str, tuple[int, int]]) -> tuple[int, int]:
    counts = Counter(sizes.values())
    common, n_common = counts.most_common(1)[0]
    if len(counts) > 1:
        for frame in fd.sequence.frames:
            hw = sizes[frame.frame_id]
            if hw != common:
                raise DataFormatError(
                    f"frame {frame.frame_id!r} is {wxh(hw)} (WxH) but {n_common} of the "
                    f"{len(sizes)} frames are {wxh(common)}.", path=frame.path,
                    fix=f"re-export the frame at {wxh(common)} or drop it from frames.csv")
    return common


def _check_camera(fd: FlightData, frame_size: tuple[int, int], example: Path) -> None:
    camera = fd.meta.get("camera")
    if not isinstance(camera, Mapping):
        return
    h, w = frame_size
    for key, actual in (("width", w), ("height", h)):
        given = camera.get(key)
        if isinstance(given, int) and not isinstance(given, bool) and given != actual:
            raise DataFormatError(
                f"camera.{key} is {given} but the frames are {w}x{h} (WxH, e.g. "
                f"{example.name}).", path=fd.root / "flight.json",
                fix=f"set camera.width: {w} and camera.height: {h}, or remove them")


def check_split_inputs(root: str | Path, n_test_frames: int | None, *, key: str,
                       path: str | Path | None = None) -> None:
    """What the run's split stage needs of the real flight at ``root``, checked at config load.

    At least two frames carry PathGuides (a train and a test frame), and ``n_test_frames``
    (when given) is at most their number. Cheap: reads frames.csv and pathguides.json
    (:func:`scenes.flight.read_flight`), no images. A flight that does not read is left to
    :func:`validate_flight` (``udav run`` calls it next, ``--dry-run`` too), which names its file.

    Raises:
        DataFormatError: fewer than two annotated frames (naming ``pathguides.json``).
        ConfigError: ``n_test_frames`` too large, naming ``key`` (e.g. ``flights[0].n_test_frames``)
            in the run config ``path``.
    """
    from scenes.errors import ToolkitError
    from scenes.flight import read_flight

    try:
        fd = read_flight(root)
    except ToolkitError:
        return
    n = len(fd.annotated_frames)  # what the split stage divides
    guides = Path(fd.root) / "pathguides.json"
    if n < 2:
        raise DataFormatError(
            f"flight {fd.name!r} has {n} frame(s) with PathGuides; at least 2 are needed for the run's "
            f"train/test split ({key.rsplit('.', 1)[0]} of the run config).", path=guides,
            fix="annotate at least two frames in pathguides.json")
    if n_test_frames is not None and n_test_frames > n:
        raise ConfigError(
            f"n_test_frames {n_test_frames} is more than the {n} annotated frames of flight "
            f"{fd.name!r} ({guides}); it must lie in 0..{n}.", key=key, path=path,
            fix=f"set n_test_frames to at most {n}, e.g. {max(1, round(0.3 * n))}, or use test_fraction")


def _check_ugv(fd: FlightData, frame_size: tuple[int, int]) -> None:
    h, w = frame_size
    for fid, xy in fd.ugv_xy.items():
        x, y = float(xy[0]), float(xy[1])
        if not (np.isfinite(x) and np.isfinite(y) and -0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
            raise DataFormatError(
                f"frame {fid!r} UGV position ({x:g}, {y:g}) lies outside the image; "
                f"{_extent_text(frame_size)}.", path=fd.root / "ugv.csv",
                fix="give the UGV's position in this frame's pixels (x right, y down), or drop the row")


def _check_pathguides(fd: FlightData, frame_size: tuple[int, int]) -> tuple[int, int]:
    """(number of PathGuides, number reaching outside the image); raise on one entirely out
    or one whose start is its target."""
    n, clipped = 0, 0
    for fid, guides in fd.pathguides.items():
        for g in guides:
            n += 1
            if float(np.linalg.norm(np.asarray(g.target_xy) - np.asarray(g.start_xy))) == 0.0:
                sx, sy = (float(v) for v in g.start_xy)
                raise DataFormatError(
                    f"frame {fid!r} PathGuide index {g.index}: its start equals its target "
                    f"({sx:g}, {sy:g}); a query needs two distinct points (the uncertainty u_i is "
                    "relative to the start-target distance).", path=fd.root / "pathguides.json",
                    fix="move the target to where the path ends, or drop this PathGuide")
            xy = g.waypoints.xy_px
            if _polyline_outside(xy, frame_size):
                raise DataFormatError(
                    f"frame {fid!r} PathGuide index {g.index}: lies entirely outside the image; "
                    f"its waypoints span {_bbox_text(xy)} but {_extent_text(frame_size)}.",
                    path=fd.root / "pathguides.json",
                    fix="redraw the PathGuide in this frame's pixels (x right, y down) or "
                        "move it to the frame it was drawn on")
            h, w = frame_size
            if not np.all((xy >= -0.5) & (xy <= np.array([w - 0.5, h - 0.5]))):
                clipped += 1
    return n, clipped


def _check_label_doc(doc: LabelMeDoc, fid: str, frame_size: tuple[int, int]) -> None:
    size = (doc.image_height, doc.image_width)
    if size != frame_size:
        raise DataFormatError(
            f"imageWidth x imageHeight is {wxh(size)} but frame {fid!r} is "
            f"{wxh(frame_size)}.", path=doc.path,
            fix="annotate the frame at its full resolution or correct imageWidth/imageHeight")
    for index, shape in enumerate(doc.shapes):
        if _shape_outside(shape, frame_size):
            raise DataFormatError(
                f"shape {index}: label {shape.label!r} ({shape.shape_type}) lies entirely "
                f"outside the image; its points span {_bbox_text(shape.points)} but "
                f"{_extent_text(frame_size)}.", path=doc.path,
                fix="move the shape onto the frame or delete it (an obstacle outside the "
                    "image would vanish from the cost map)")


def _check_label_names(doc: LabelMeDoc, names: tuple[str, ...],
                       mapping: Mapping[str, str | None], unknown_labels: str) -> Counter[str]:
    """Labels (after mapping) that are not classes, counted; raise on the first with "error"."""
    ignored: Counter[str] = Counter()
    for index, shape in enumerate(doc.shapes):
        label = mapping.get(shape.label, shape.label)
        if label is None or label in names:
            continue
        if unknown_labels == "ignore":
            ignored[label] += 1
            continue
        renamed = f" (mapped from {shape.label!r})" if label != shape.label else ""
        key = _yaml_scalar(shape.label)
        near = difflib.get_close_matches(label, names, n=1, cutoff=0.5)
        value = near[0] if near else "<class>"
        raise DataFormatError(
            f"shape {index}: label {label!r}{renamed} is not a class; classes are "
            f"{', '.join(names)}.", path=doc.path,
            fix=f"add it to costs.label_mapping (e.g. label_mapping: {{{key}: {value}}}, or "
                f"{{{key}: null}} to drop it) or set costs.unknown_labels: ignore")
    return ignored


def _yaml_scalar(text: str) -> str:
    """``text`` as a YAML flow-mapping key: plain when safe, else double-quoted."""
    plain = re.fullmatch(r"[A-Za-z_](?:[A-Za-z0-9_. -]*[A-Za-z0-9_.-])?", text)
    return text if plain else json.dumps(text)
