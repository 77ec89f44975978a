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
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from costmaps.build import CostMap
from scenes.errors import DataFormatError, MissingFileError
from scenes.io import atomic_write_bytes, read_json, write_json

LETHAL_NODATA = -1.0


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


def load_npy(path: str | Path) -> CostMap:
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "cost map (.npy)")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise DataFormatError(f"not a NumPy array file ({err}).", path=path) from None
    meta = read_json(_sidecar(path), "cost map sidecar") if _sidecar(path).is_file() else {}
    if arr.ndim != 2:
        raise DataFormatError(f"cost map must be 2-D, got shape {arr.shape}.", path=path)
    tr = meta.get("transform")
    return CostMap(arr.astype(np.float32), meta.get("gsd_m"), meta.get("class_table_hash", ""),
                   meta.get("frame_id", ""), None if tr is None else tuple(tr), meta.get("crs"),
                   dict(meta.get("meta") or {}))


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
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "cost map (GeoTIFF)")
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
    except RasterioIOError as err:
        raise DataFormatError(f"cannot read raster ({err}).", path=path) from None
    if nodata is not None:
        data[data == np.float32(nodata)] = np.inf
    gsd = tags.get("UDAV_GSD_M", "")
    try:
        meta = json.loads(tags.get("UDAV_META", "{}"))
    except json.JSONDecodeError:
        meta = {}
    return CostMap(data, float(gsd) if gsd else None, tags.get("UDAV_CLASS_TABLE_HASH", ""),
                   tags.get("UDAV_FRAME_ID", ""), transform, crs, meta)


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
    """Read a .npy or GeoTIFF cost map."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return load_npy(path)
    if suffix in (".tif", ".tiff"):
        return load_geotiff(path)
    raise DataFormatError(f"cannot read cost maps from {suffix!r} files.", path=path,
                          fix="use .npy or .tif")
