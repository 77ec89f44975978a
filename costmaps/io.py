"""Save and load cost maps: NPY (+ JSON sidecar), GeoTIFF (rasterio), colour PNG preview.

Lethal convention on disk:

* NPY: the float32 array as is, ``inf`` for lethal cells; metadata in ``<stem>.json``.
* GeoTIFF: one float32 band; lethal cells are written as the nodata value
  :data:`LETHAL_NODATA` (-1, never a valid cost since costs are >= 0), and the tag
  ``UDAV_LETHAL=nodata`` says so. :func:`load_geotiff` turns nodata back into ``inf``.
  The affine transform and CRS are written when the map is georeferenced; the gsd,
  class-table hash and frame id go into tags.
* PNG: for people only (viridis-like colours of log cost, lethal in black).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from costmaps.build import CostMap
from scenes.errors import DataFormatError, MissingFileError
from scenes.images import wxh
from scenes.io import atomic_write_bytes, read_json, write_json

LETHAL_NODATA = -1.0

#: The fix of every unreadable or invalid cost map file.
REBUILD_FIX = "rebuild it with `udav costmap` (a damaged map is rebuilt, not skipped)"


def _sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def _meta(cm: CostMap) -> dict[str, object]:
    return {"gsd_m": cm.gsd_m, "class_table_hash": cm.class_table_hash, "frame_id": cm.frame_id,
            "transform": None if cm.transform is None else list(cm.transform), "crs": cm.crs,
            "meta": cm.meta, "shape": list(cm.shape), "lethal": "inf"}


def save_npy(cm: CostMap, path: str | Path) -> Path:
    """Write ``path`` (.npy float32, inf = lethal) and its ``.json`` sidecar atomically."""
    import io

    path = Path(path)
    buf = io.BytesIO()
    np.save(buf, np.asarray(cm.cost, dtype=np.float32), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())
    write_json(_sidecar(path), _meta(cm))
    return path


def _unreadable(path: Path, what: str, detail: str = "") -> DataFormatError:
    """The one error for a cost map file that cannot be read (empty, truncated, foreign)."""
    try:
        size = path.stat().st_size
    except OSError:  # pragma: no cover - vanished between the check and the read
        size = -1
    state = "is empty (0 bytes)" if size == 0 else f"{what} ({size} bytes{', ' if detail else ''}" \
        f"{detail[:160]})"
    return DataFormatError(f"cost map {state}; expected a cost map written by `udav costmap`.",
                           path=path, fix=REBUILD_FIX)


def _checked_cost(arr: NDArray[Any], path: Path) -> NDArray[np.float32]:
    """``arr`` as a float32 (H, W) cost grid, or a DataFormatError naming ``path`` and the
    first bad cell (NaN, negative or -inf)."""
    if arr.ndim != 2 or 0 in arr.shape:
        raise DataFormatError(f"cost map must be a non-empty 2-D (H, W) array, got shape "
                              f"{arr.shape}.", path=path, fix=REBUILD_FIX)
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.number) \
            or np.issubdtype(arr.dtype, np.complexfloating):
        raise DataFormatError(f"cost map must hold real numbers, got dtype {arr.dtype}.",
                              path=path, fix=REBUILD_FIX)
    cost = arr.astype(np.float32)
    for bad, what in ((np.isnan(cost), "NaN"), (cost < 0, "a negative value")):
        if bad.any():
            r, c = (int(v) for v in np.argwhere(bad)[0])
            shown = what if what == "NaN" else f"{what} ({float(cost[r, c])})"
            raise DataFormatError(f"cost map has {shown} at (row {r}, col {c}) "
                                  f"({int(bad.sum())} such cell(s)); expected finite costs >= 0 "
                                  "and +inf for lethal cells.", path=path, fix=REBUILD_FIX)
    return cost


def load_npy(path: str | Path) -> CostMap:
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "cost map (.npy)", "build it with `udav costmap`")
    try:
        arr = np.load(path, allow_pickle=False)
    except EOFError:
        raise _unreadable(path, "is truncated (no array data)") from None
    except (ValueError, OSError) as err:
        if "pickle" in str(err):  # numpy's text would advise allow_pickle=: never for a cost map
            raise _unreadable(path, "has no NumPy .npy header") from None
        raise _unreadable(path, "is truncated or not a NumPy .npy array", str(err)) from None
    if not isinstance(arr, np.ndarray):  # an .npz archive under an .npy name
        arr.close()
        raise DataFormatError("is an .npz archive, not a single .npy array; expected a (H, W) .npy "
                              "cost map.", path=path, fix=REBUILD_FIX)
    cost = _checked_cost(arr, path)
    meta = read_json(_sidecar(path), "cost map sidecar") if _sidecar(path).is_file() else {}
    if not isinstance(meta, dict):
        raise DataFormatError(f"cost map sidecar must be a JSON object, got "
                              f"{type(meta).__name__}.", path=_sidecar(path), fix=REBUILD_FIX)
    tr = meta.get("transform")
    try:
        return CostMap(cost, meta.get("gsd_m"), meta.get("class_table_hash", ""),
                       meta.get("frame_id", ""), None if tr is None else tuple(tr), meta.get("crs"),
                       dict(meta.get("meta") or {}))
    except (TypeError, ValueError) as err:  # a sidecar with values of the wrong type
        if isinstance(err, DataFormatError) and err.path is not None:
            raise
        raise DataFormatError(f"bad metadata ({err}).", path=_sidecar(path),
                              fix=REBUILD_FIX) from None


def save_geotiff(cm: CostMap, path: str | Path) -> Path:
    """Write a single-band float32 GeoTIFF (lethal -> nodata -1), atomically."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning
    from rasterio.io import MemoryFile
    from rasterio.transform import Affine

    path = Path(path)
    h, w = cm.shape
    data = np.where(np.isfinite(cm.cost), cm.cost, LETHAL_NODATA).astype(np.float32)
    profile: dict[str, object] = {"driver": "GTiff", "height": h, "width": w, "count": 1,
                                  "dtype": "float32", "nodata": LETHAL_NODATA,
                                  "compress": "deflate"}
    if cm.transform is not None:
        profile["transform"] = Affine(*cm.transform)
    if cm.crs is not None:
        profile["crs"] = rasterio.crs.CRS.from_user_input(cm.crs)
    with warnings.catch_warnings(), MemoryFile() as mem:
        warnings.simplefilter("ignore", NotGeoreferencedWarning)  # plain pixel grids are fine
        with mem.open(**profile) as dst:
            dst.write(data, 1)
            dst.update_tags(UDAV_LETHAL="nodata", UDAV_GSD_M="" if cm.gsd_m is None else repr(cm.gsd_m),
                            UDAV_CLASS_TABLE_HASH=cm.class_table_hash, UDAV_FRAME_ID=cm.frame_id,
                            UDAV_META=json.dumps(cm.meta, sort_keys=True, default=str),
                            UDAV_GEOREFERENCED="1" if cm.transform is not None else "0")
        atomic_write_bytes(path, mem.read())
    return path


def load_geotiff(path: str | Path) -> CostMap:
    """Read a GeoTIFF written by :func:`save_geotiff` (or any single-band raster: its nodata
    cells become lethal)."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioError

    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "cost map (GeoTIFF)", "build it with `udav costmap`")
    if path.stat().st_size == 0:
        raise _unreadable(path, "is empty")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            src = rasterio.open(path)
        with src:
            data = src.read(1).astype(np.float32)
            nodata = src.nodata
            tags = src.tags()
            georef = tags.get("UDAV_GEOREFERENCED", "1" if src.crs is not None else "0") == "1"
            transform = tuple(src.transform)[:6] if georef else None
            crs = src.crs.to_string() if (src.crs is not None and georef) else None
    except (RasterioError, OSError, ValueError) as err:
        raise _unreadable(path, "is truncated or not a GeoTIFF", str(err)) from None
    if nodata is not None:
        data[np.isnan(data) if math.isnan(nodata) else data == np.float32(nodata)] = np.inf
    data = _checked_cost(data, path)
    gsd_tag = tags.get("UDAV_GSD_M", "")
    try:
        gsd = float(gsd_tag) if gsd_tag else None
    except ValueError:
        raise DataFormatError(f"tag UDAV_GSD_M = {gsd_tag!r} is not a number.", path=path,
                              fix=REBUILD_FIX) from None
    try:
        meta = json.loads(tags.get("UDAV_META", "{}"))
    except json.JSONDecodeError:
        meta = {}
    return CostMap(data, gsd, tags.get("UDAV_CLASS_TABLE_HASH", ""),
                   tags.get("UDAV_FRAME_ID", ""), transform, crs,
                   meta if isinstance(meta, dict) else {})


def colorize(cost: NDArray[np.floating]) -> NDArray[np.uint8]:
    """(H, W) costs -> (H, W, 3) uint8 RGB: log-scaled finite costs through matplotlib's
    viridis, lethal cells black."""
    from matplotlib import colormaps

    c = np.asarray(cost, dtype=np.float64)
    finite = np.isfinite(c)
    out = np.zeros(c.shape + (3,), dtype=np.uint8)
    if finite.any():
        lo, hi = float(c[finite].min()), float(c[finite].max())
        v = np.log1p(c[finite] - lo) / (math.log1p(hi - lo) if hi > lo else 1.0)
        out[finite] = (colormaps["viridis"](v)[:, :3] * 255).round().astype(np.uint8)
    return out


def save_png(cm: CostMap, path: str | Path) -> Path:
    """A colour preview for people (not read back)."""
    from scenes.images import write_rgb

    return write_rgb(path, colorize(cm.cost))


def save_costmap(cm: CostMap, path: str | Path) -> Path:
    """Dispatch on the suffix: .npy, .tif/.tiff, .png."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return save_npy(cm, path)
    if suffix in (".tif", ".tiff"):
        return save_geotiff(cm, path)
    if suffix == ".png":
        return save_png(cm, path)
    raise DataFormatError(f"unknown cost map format {suffix!r}.", path=path,
                          fix="use .npy, .tif or .png")


def load_costmap(path: str | Path) -> CostMap:
    """Read a .npy or GeoTIFF cost map.

    Raises :class:`MissingFileError` when ``path`` is not a file and
    :class:`DataFormatError` naming ``path`` when it cannot be read (empty, truncated, not
    an array) or holds NaN / negative costs (with the first bad cell).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return load_npy(path)
    if suffix in (".tif", ".tiff"):
        return load_geotiff(path)
    raise DataFormatError(f"cannot read cost maps from {suffix!r} files.", path=path,
                          fix="use .npy or .tif")


def check_costmap_shape(path: str | Path, cost_shape: Sequence[int],
                        frame_size: tuple[int, int]) -> None:
    """Refuse a cost map whose (H, W) differs from its frame's (height, width).

    Args:
        path: the cost map file (named in the error).
        cost_shape: the cost array's shape, (H, W) or (H, W, ...).
        frame_size: (height, width) of the frame in pixels.
    """
    hw = (int(cost_shape[0]), int(cost_shape[1])) if len(cost_shape) >= 2 else None
    frame_hw = (int(frame_size[0]), int(frame_size[1]))
    if hw is None:
        raise DataFormatError(f"cost map has shape {tuple(cost_shape)}, expected (H, W) = "
                              f"{frame_hw}.", path=path,
                              fix="rebuild the cost maps with `udav costmap` from this flight's "
                                  "frames")
    if hw != frame_hw:
        raise DataFormatError(f"cost map is {wxh(hw)} (WxH) but its frame is {wxh(frame_hw)}.",
                              path=path,
                              fix="rebuild the cost maps with `udav costmap` from this flight's "
                                  "frames")
