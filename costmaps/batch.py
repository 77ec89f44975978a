"""Build the cost maps of many frames: LabelMe labels of a flight, mask PNGs or probability NPZs.

Outputs per frame ``OUT/<frame_id>.npy`` (+ ``.json`` sidecar), optionally ``.tif``
(GeoTIFF) and ``.png`` (colour preview), and ``OUT/manifest.json`` (config, hashes).
Frames whose outputs exist with the same producer hash are skipped (resumable).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from costmaps.build import CostMap, cost_from_labelme, cost_from_mask, cost_from_probs
from costmaps.config import CostConfig
from costmaps.io import save_costmap
from scenes.errors import DataFormatError, MissingFileError
from scenes.io import file_hash, read_json, stable_hash, write_json
from scenes.manifest import build_manifest

Source = Literal["labels", "masks", "probs"]


@dataclass(frozen=True)
class BuiltCostMap:
    frame_id: str
    path: Path
    skipped: bool


def read_probs_npz(path: str | Path, classes: tuple[str, ...]) -> np.ndarray:
    """(C, H, W) float32 probabilities from ``udav segment predict``'s NPZ (``probs_u8`` / 255,
    ``class_names``), checked against the configured classes."""
    path = Path(path)
    try:
        with np.load(path) as z:
            if "probs_u8" in z:
                probs = z["probs_u8"].astype(np.float32) / 255.0
            elif "probs" in z:
                probs = z["probs"].astype(np.float32)
            else:
                raise KeyError("probs_u8")
            names = tuple(str(n) for n in z["class_names"]) if "class_names" in z else classes
    except (KeyError, ValueError, OSError) as err:
        raise DataFormatError(f"not a class-probability NPZ ({err}).", path=path,
                              fix="write it with `udav segment predict`") from None
    if names != classes:
        raise DataFormatError(f"probability classes {list(names)} differ from the cost table's "
                              f"{list(classes)}.", path=path, fix="set 'classes' in the cost config")
    return probs


def _sound_npy(path: Path) -> bool:
    """The .npy header reads and the file holds all its data (a damaged map is rebuilt, not skipped)."""
    try:
        return bool(np.load(path, mmap_mode="r", allow_pickle=False).ndim == 2)
    except (OSError, ValueError, EOFError):
        return False


def read_mask_png(path: str | Path) -> np.ndarray:
    from scenes.images import imread_unchanged

    m = imread_unchanged(path)
    if m is None or m.ndim != 2:
        raise DataFormatError("not a single-channel class-id image.", path=path,
                              fix="write (H, W) uint8 class ids as PNG")
    return m


def _inputs(source: Source, *, flight: Path | None, masks: Path | None
            ) -> tuple[list[tuple[str, Path]], float | None]:
    if flight is not None:
        from scenes.flight import read_flight

        fd = read_flight(flight)
        if source == "labels":
            items = sorted(fd.labels.items())
        else:
            sub = "masks" if source == "masks" else "probs"
            ext = ".png" if source == "masks" else ".npz"
            items = [(fid, flight / sub / f"{fid}{ext}") for fid in fd.frame_ids
                     if (flight / sub / f"{fid}{ext}").is_file()]
        return items, fd.gsd_m
    assert masks is not None
    if not masks.is_dir():
        raise MissingFileError(masks, "input folder")
    pattern = {"labels": "*.json", "masks": "*.png", "probs": "*.npz"}[source]
    files = sorted(p for p in masks.glob(pattern) if not p.name.startswith("."))
    files = files + (sorted(masks.glob("*.npy")) if source in ("masks", "probs") else [])
    return [(p.stem, p) for p in files], None


def build_one(source: Source, path: Path, config: CostConfig, *, gsd_m: float | None,
              frame_id: str, soft: bool = True) -> CostMap:
    """One input file -> :class:`CostMap`."""
    if source == "labels":
        return cost_from_labelme(path, config, gsd_m=gsd_m, frame_id=frame_id)
    if source == "masks":
        mask = np.load(path, allow_pickle=False) if path.suffix == ".npy" else read_mask_png(path)
        return cost_from_mask(mask, config, gsd_m=gsd_m, frame_id=frame_id,
                              meta={"path": str(path)})
    probs = (np.load(path, allow_pickle=False) if path.suffix == ".npy"
             else read_probs_npz(path, config.classes))
    return cost_from_probs(probs, config, soft=soft, gsd_m=gsd_m, frame_id=frame_id,
                           meta={"path": str(path)})


def build_costmaps(out_dir: str | Path, config: CostConfig, *, source: Source = "labels",
                   flight: str | Path | None = None, inputs: str | Path | None = None,
                   gsd_m: float | None = None, formats: Iterable[str] = ("npy",),
                   soft: bool = True, progress: bool = True) -> list[BuiltCostMap]:
    """Build a cost map per frame (see the module docstring); returns what was written/skipped.

    Args:
        out_dir: output folder.
        config: the class-cost table and clearance.
        source: "labels" (LabelMe JSON), "masks" (uint8 class-id PNG / .npy) or "probs"
            ((C, H, W) NPZ from ``udav segment predict`` / .npy).
        flight: a flight folder (labels from ``labels/``, masks from ``masks/``, probs from
            ``probs/``), or ``inputs``: a folder of such files named ``<frame_id>.<ext>``.
        gsd_m: metres per pixel (overrides the flight's ``gsd_m``).
        formats: any of "npy", "tif", "png" ("npy" is always written; it is what planners read).
    """
    if (flight is None) == (inputs is None):
        raise DataFormatError("give exactly one of a flight folder or an input folder.",
                              fix="use --flight DIR or --masks DIR")
    out = Path(out_dir)
    items, flight_gsd = _inputs(source, flight=None if flight is None else Path(flight),
                                masks=None if inputs is None else Path(inputs))
    if not items:
        where = flight if flight is not None else inputs
        raise MissingFileError(Path(str(where)), f"{source} inputs",
                               "check --from and the folder's contents")
    gsd = gsd_m if gsd_m is not None else flight_gsd
    fmts = {"npy", *formats}
    bad = fmts - {"npy", "tif", "png"}
    if bad:
        raise DataFormatError(f"unknown cost map format(s) {sorted(bad)}; use npy, tif, png.")
    base_hash = stable_hash("costmap", config.table_hash(), source, soft, gsd)
    done: list[BuiltCostMap] = []
    for fid, path in tqdm(items, desc="cost maps", disable=not progress, unit="frame"):
        producer = stable_hash(base_hash, file_hash(path))
        target = out / f"{fid}.npy"
        side = target.with_suffix(".json")
        if target.is_file() and side.is_file():
            meta = read_json(side).get("meta", {})
            if meta.get("producer_hash") == producer and _sound_npy(target) and all(
                    (out / f"{fid}.{f}").is_file() for f in fmts):
                done.append(BuiltCostMap(fid, target, True))
                continue
        cm = build_one(source, path, config, gsd_m=gsd, frame_id=fid, soft=soft)
        cm = CostMap(cm.cost, cm.gsd_m, cm.class_table_hash, cm.frame_id, cm.transform, cm.crs,
                     {**cm.meta, "producer_hash": producer})
        for f in sorted(fmts - {"npy"}):
            save_costmap(cm, out / f"{fid}.{f}")
        save_costmap(cm, target)  # last: its sidecar marks the frame as done
        done.append(BuiltCostMap(fid, target, False))
    write_json(out / "manifest.json", build_manifest(
        config, extra={"stage": "costmap", "source": source, "soft": soft, "gsd_m": gsd,
                       "class_table_hash": config.table_hash(),
                       "frames": [d.frame_id for d in done]}))
    return done
