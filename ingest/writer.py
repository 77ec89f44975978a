"""Writing a flight folder in the toolkit's layout (:mod:`scenes.flight` reads it back).

:func:`write_flight` writes ``flight.json``, ``frames.csv`` (copying frames from outside
``frames/``), ``pathguides.json`` and ``ugv.csv``; :func:`write_labelme` writes one LabelMe
5.x file. Ingest (video, LabelMe folders) and the sample-world simulator write through
these, so every flight the toolkit makes reads back with :func:`scenes.flight.read_flight`.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from scenes.errors import DataFormatError, MissingFileError
from scenes.flight import FRAMES_OPTIONAL, FRAMES_REQUIRED
from scenes.frames import Frame, Sequence
from scenes.io import atomic_write_text, write_json
from scenes.labelme import LABELME_VERSION, MAX_IMAGE_SIDE_PX, Shape, _is_whole
from scenes.pathguides import PathGuide, write_pathguides

__all__ = ["write_flight", "write_labelme", "write_ugv_csv"]


# ---------------------------------------------------------------- flight folder

def _fmt(v: float | None) -> str:
    return "" if v is None else repr(float(v))


def _relative_in(path: Path, folder: Path) -> Path | None:
    """``path`` relative to ``folder`` when it lies inside it, as written (a link in ``folder``
    to another disk counts as inside) or once both are resolved; else None."""
    lexical = Path(os.path.normpath(os.path.abspath(path)))
    for a, b in ((lexical, Path(os.path.abspath(folder))), (path.resolve(), folder.resolve())):
        if a.is_relative_to(b):
            return a.relative_to(b)
    return None


def write_flight(root: str | Path, name: str, frames: Iterable[Frame], *,
                 gsd_m: float | None = None, camera: Mapping[str, Any] | None = None,
                 pathguides: Mapping[str, Iterable[PathGuide]] | Iterable[PathGuide] | None = None,
                 ugv_xy: Mapping[str, Any] | None = None,
                 ugv_source: str | Mapping[str, str] = "",
                 extra_meta: Mapping[str, Any] | None = None) -> Path:
    """Write a flight folder in the native layout and return ``root``.

    Frame images already inside ``root/frames/`` are referenced in place; others are
    copied there. LabelMe files are not written here: put them in ``root/labels``
    (e.g. with ``scenes.labelme``). Every file is written atomically; the result
    reads back with :func:`read_flight`.
    """
    root = Path(root)
    frames_dir = root / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    frames = list(frames)
    if not frames:
        raise DataFormatError(f"flight {name!r}: no frames to write.")
    Sequence(name, tuple(frames), root)  # validates unique ids
    meta: dict[str, Any] = {**(extra_meta or {}), "name": name}
    if gsd_m is not None:
        meta["gsd_m"] = float(gsd_m)
    if camera:
        meta["camera"] = dict(camera)
    write_json(root / "flight.json", meta)

    optional = [c for c in FRAMES_OPTIONAL if any(getattr(f, c) is not None for f in frames)]
    lines = [",".join([*FRAMES_REQUIRED, *optional])]
    for f in frames:
        src = Path(f.path)
        rel = _relative_in(src, frames_dir)
        if rel is None:
            dst = frames_dir / src.name
            if not src.is_file():
                raise MissingFileError(src, f"image of frame {f.frame_id!r}") from None
            shutil.copy2(src, dst)
            rel = Path(src.name)
        cells = [f.frame_id, rel.as_posix(), repr(float(f.timestamp_s))]
        cells += [_fmt(getattr(f, c)) for c in optional]
        lines.append(",".join(cells))
    atomic_write_text(root / "frames.csv", "\n".join(lines) + "\n")

    if pathguides is not None:
        write_pathguides(root / "pathguides.json", pathguides)
    if ugv_xy is not None:
        write_ugv_csv(root / "ugv.csv", ugv_xy, ugv_source)
    return root


def write_ugv_csv(path: str | Path, ugv_xy: Mapping[str, Any],
                  ugv_source: str | Mapping[str, str] = "") -> Path:
    """Write ``ugv.csv`` atomically: frame id -> (2,) x/y px, in ``ugv_xy``'s order."""
    rows = ["frame_id,x_px,y_px,source"]
    for fid, xy in ugv_xy.items():
        arr = np.asarray(xy, dtype=np.float64).reshape(2)
        s = ugv_source if isinstance(ugv_source, str) else ugv_source.get(fid, "")
        rows.append(f"{fid},{float(arr[0])!r},{float(arr[1])!r},{s}")
    return atomic_write_text(path, "\n".join(rows) + "\n")


# ---------------------------------------------------------------- LabelMe


def write_labelme(
    path: str | Path,
    shapes: Iterable[Shape | Mapping[str, Any]],
    image_path: str | Path,
    height: int,
    width: int,
    *,
    flags: Mapping[str, Any] | None = None,
) -> Path:
    """Write a LabelMe 5.x file (atomically) that LabelMe opens and :func:`read_labelme` reads.

    Args:
        path: the JSON file to write.
        shapes: :class:`Shape` objects or mappings with ``label``, ``points`` ((K, 2) x/y px)
            and optional ``shape_type`` (default "polygon"), ``group_id``, ``flags``, ``mask``
            ((h, w) bool patch for mask shapes), ``description``.
        image_path: the frame; a relative path is written as given (relative to the JSON's
            folder), an absolute one is made relative to the JSON's folder.
        height, width: the frame's size in pixels.
        flags: file-level flags.

    ``imageData`` is written as null (the frame stays a separate file).
    """
    path = Path(path)
    ip = Path(image_path)
    if ip.is_absolute():
        ip = Path(os.path.relpath(ip, path.parent.resolve()))
    records = []
    for i, s in enumerate(shapes):
        shape = s if isinstance(s, Shape) else _shape_from_mapping(s, i, path)
        mask_b64 = None
        if shape.mask is not None:
            buf = io.BytesIO()
            # 0/1 grey PNG, exactly what LabelMe itself stores (utils.img_arr_to_b64)
            Image.fromarray(shape.mask.astype(np.uint8)).save(buf, "PNG")
            mask_b64 = base64.b64encode(buf.getvalue()).decode("ascii")
        records.append({
            "label": shape.label,
            "points": shape.points.tolist(),
            "group_id": shape.group_id,
            "description": shape.description,
            "shape_type": shape.shape_type,
            "flags": dict(shape.flags),
            "mask": mask_b64,
        })
    for key, value in (("height", height), ("width", width)):
        if not _is_whole(value) or not 1 <= value <= MAX_IMAGE_SIDE_PX:
            raise DataFormatError(f"{key} must be an integer in 1..{MAX_IMAGE_SIDE_PX}, "
                                  f"got {value!r}.", path=path)
    doc = {
        "version": LABELME_VERSION,
        "flags": dict(flags or {}),
        "shapes": records,
        "imagePath": ip.as_posix(),
        "imageData": None,
        "imageHeight": int(height),
        "imageWidth": int(width),
    }
    return atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def _shape_from_mapping(s: Mapping[str, Any], index: int, path: Path) -> Shape:
    try:
        return Shape(label=str(s["label"]), shape_type=s.get("shape_type") or "polygon",
                     points=np.asarray(s["points"], dtype=np.float64),
                     group_id=s.get("group_id"), flags=dict(s.get("flags") or {}),
                     mask=s.get("mask"), description=s.get("description") or "")
    except KeyError as err:
        raise DataFormatError(f"shape {index}: missing key {err.args[0]!r}.", path=path) from None
    except DataFormatError as err:
        raise DataFormatError(f"shape {index}: {err}", path=path) from None
    except (TypeError, ValueError) as err:
        raise DataFormatError(f"shape {index}: points must be (K, 2) numbers ({err}).",
                              path=path) from None
