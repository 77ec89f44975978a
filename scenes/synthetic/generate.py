"""`generate_flight`: write the synthetic sample flight in the real-flight layout plus ground truth.

Output (``out_dir``)::

    flight.json, frames.csv, frames/<id>.jpg, labels/<id>.json, pathguides.json, ugv.csv

PathGuide 1 of a planning frame at time t re-traces the UGV's true route from t to
t + ``lookahead_s`` (cut where it would leave the image); its entry carries
``"horizon_s"``, the seconds it spans. ``ugv.csv`` lists the frames in which the UGV
is inside the image (with the default camera lead: all of them).
    ground_truth/
      homographies.json  {"convention": ..., "frames": {id: {"H_frame_from_world": 3x3,
                          "H_world_from_frame": 3x3}}, "pairs": [{"ref": id_t, "cur": id_t+1,
                          "H_ref_from_cur": 3x3}, ...]}
      ugv_gt.csv         frame_id,timestamp_s,x_px,y_px,world_x,world_y,heading_deg,inside
      masks/<id>.png     true class ids per frame (uint8, ids of ClassMap(); 0 = background)
      world.png, world_mask.png   the world mosaic and its class mask
      scene.json         config, world size, gsd, object counts, annotated frames

World coordinates are world-mosaic pixels (x right, y down, ``gsd_m`` m/px).
``H_frame_from_world`` maps world pixels into a frame's pixels; ``H_ref_from_cur``
maps frame t+1 pixels into frame t (= ``H_frame_from_world[t] @ H_world_from_frame[t+1]``).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon, box
from tqdm import tqdm

from scenes.coords import apply_homography
from scenes.errors import ConfigError, DataFormatError
from scenes.flight import write_flight
from scenes.frames import Frame
from scenes.io import atomic_write_text, write_json
from scenes.labelme import write_labelme
from scenes.pathguides import PathGuide
from scenes.synthetic import textures as tx
from scenes.synthetic.agents import paint_ugv, place_agents
from scenes.synthetic.camera import (
    Motion,
    camera_homographies,
    frame_corners,
    make_trail,
    translate,
)
from scenes.synthetic.config import SyntheticConfig
from scenes.synthetic.guides import alternative_guides, forward_guide
from scenes.synthetic.world import CLASSES, build_static

GT_DIR = "ground_truth"
_MARGIN_PX = 48


def _encode(path: Path, arr: NDArray[Any], params: list[int] | None = None) -> None:
    """Plain (not fsync'd) write: the whole flight is built in a scratch folder and renamed."""
    ok, buf = cv2.imencode(path.suffix, arr, params or [])
    if not ok:
        raise DataFormatError(f"cannot encode {arr.shape} array as {path.suffix}.", path=path)
    path.write_bytes(buf.tobytes())


def _png(path: Path, arr: NDArray[np.uint8]) -> None:
    _encode(path, arr)


def _check_target(out: Path) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"{out} exists and is not a folder.", key="out",
                          fix="choose a new output folder")
    if any(out.iterdir()) and not (out / GT_DIR / "scene.json").is_file():
        raise ConfigError(f"{out} is not empty and is not a synthetic flight; refusing to replace it.",
                          key="out", fix="choose a new or empty output folder")


def _project_polygon(poly_world: NDArray[np.float64], H_frame_from_world: NDArray[np.float64],
                     frame_box: Polygon) -> list[NDArray[np.float64]]:
    """World polygon -> list of (K, 2) frame-pixel polygons clipped to the frame (may be empty)."""
    pts = apply_homography(H_frame_from_world, poly_world)
    geom = Polygon(pts)
    if not geom.is_valid:
        geom = shapely.make_valid(geom)
    clipped = geom.intersection(frame_box)
    if clipped.is_empty:
        return []
    parts = [clipped] if clipped.geom_type == "Polygon" else [
        g for g in getattr(clipped, "geoms", []) if g.geom_type == "Polygon"]
    out = []
    for part in parts:
        if part.area < 2.0:
            continue
        xy = np.asarray(part.exterior.coords, dtype=np.float64)[:-1]
        if len(xy) >= 3:
            out.append(np.round(xy, 2))
    return out


def generate_flight(out_dir: str | Path, config: SyntheticConfig | None = None, *,
                    progress: bool = False) -> Path:
    """Generate the synthetic flight into ``out_dir`` (layout in the module docstring).

    Deterministic: the same ``config`` (seed included) gives byte-identical
    frames, masks and annotations. The flight is built in a scratch folder beside
    ``out_dir`` and renamed into place at the end, so an interrupted run leaves no
    half-written flight. An existing synthetic flight at ``out_dir`` is replaced; any
    other non-empty folder is refused. Returns ``out_dir``.
    """
    cfg = config or SyntheticConfig()
    out = Path(out_dir)
    _check_target(out)
    work = out.parent / f".{out.name}.partial"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    try:
        _generate(work, cfg, progress)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(work, out)
    return out


def _generate(out: Path, cfg: SyntheticConfig, progress: bool) -> None:
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()
    w, h = cfg.width, cfg.height
    n = cfg.n_frames
    times = np.arange(n) / cfg.fps
    speed_px = cfg.px(cfg.ugv_speed_mps)
    travel = speed_px * times[-1]
    s0 = 0.75 * w
    trail = make_trail(cfg, s0 + travel + (cfg.camera_lead + 1.2) * w + speed_px * cfg.lookahead_s,
                       rng)
    motion = Motion(times, s0, speed_px, 0.2 * trail.half_width_px, rng.uniform(15, 30),
                    rng.uniform(0, 2 * np.pi))
    H_wf = camera_homographies(cfg, trail, motion, rng)
    corners = frame_corners(w, h)
    world_corners = np.stack([apply_homography(H, corners) for H in H_wf])
    lo = world_corners.reshape(-1, 2).min(axis=0)
    hi = world_corners.reshape(-1, 2).max(axis=0)
    offset = _MARGIN_PX - np.floor(lo)
    trail = trail.shifted(offset)
    H_wf = translate(H_wf, offset)
    world_corners = world_corners + offset
    world_w, world_h = (np.ceil(hi - lo) + 2 * _MARGIN_PX).astype(int)
    shape = (int(world_h), int(world_w))
    coverage = shapely.union_all([Polygon(c) for c in world_corners]).buffer(0)

    rgb_world, mask_world, objects, placer = build_static(cfg, shape, trail, coverage, rng)
    agents = place_agents(cfg, placer, float(times[-1]), rng)
    clouds = tx.smooth_noise((shape[0] + 2 * _MARGIN_PX, shape[1] + 2 * _MARGIN_PX + int(times[-1] * 8)),
                             max(w, h) * 0.6, rng)
    wind_px_s = 6.0

    H_fw = np.stack([np.linalg.inv(H) for H in H_wf])
    H_fw = H_fw / H_fw[:, 2:3, 2:3]
    frame_ids = [f"f{i:04d}" for i in range(n)]
    ugv_world, ugv_heading = motion.ugv_pose(trail, times)
    ugv_frame = np.stack([apply_homography(H_fw[i], ugv_world[i][None])[0] for i in range(n)])
    look_frames = int(round(cfg.lookahead_s * cfg.fps))
    annotated = [i for i in range(0, n, cfg.annotate_every) if i + look_frames <= n - 1]
    if not annotated:
        raise ConfigError(f"no frame can carry PathGuides: lookahead_s={cfg.lookahead_s} needs "
                          f"{look_frames + 1} frames at fps={cfg.fps}, got n_frames={n}.",
                          key="n_frames", fix="give more frames or a shorter lookahead_s")
    frame_box = box(-0.5, -0.5, w - 0.5, h - 0.5)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - (w - 1) / 2) / (w / 2)) ** 2 + ((yy - (h - 1) / 2) / (h / 2)) ** 2
    vignette = (1.0 - np.float32(0.35 * cfg.lighting) * r2)[..., None]  # lens fall-off, fixed in the frame
    ext = cfg.image_format
    gains = 1.0 + cfg.lighting * 0.6 * np.sin(2 * np.pi * np.arange(n) / rng.uniform(25, 50)
                                               + rng.uniform(0, 2 * np.pi))
    tint = (1.0 + rng.normal(0, 0.015, size=(n, 3))).astype(np.float32)
    blur = rng.uniform(*cfg.blur_sigma, size=n)
    noise_seeds = rng.integers(0, 2**31, size=n)
    guide_rng = np.random.default_rng(rng.integers(2**31))

    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / GT_DIR / "masks").mkdir(parents=True, exist_ok=True)
    frames: list[Frame] = []
    guides: list[PathGuide] = []
    lat0, lon0 = 47.0, 8.0
    m_per_deg_lat = 111_320.0
    m_per_deg_lon = m_per_deg_lat * np.cos(np.deg2rad(lat0))
    clearance_px = cfg.guide_clearance_m / cfg.gsd_m
    for i in tqdm(range(n), desc="synthetic frames", disable=not progress):
        t = float(times[i])
        x0, y0 = np.floor(world_corners[i].min(axis=0)).astype(int) - 4
        x1, y1 = np.ceil(world_corners[i].max(axis=0)).astype(int) + 5
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, shape[1]), min(y1, shape[0])
        canvas = rgb_world[y0:y1, x0:x1].copy()
        cmask = mask_world[y0:y1, x0:x1].copy()
        origin = (float(x0), float(y0))
        cx = _MARGIN_PX + int(wind_px_s * t)
        shade = 1.0 - cfg.lighting * np.clip(clouds[y0 + _MARGIN_PX:y1 + _MARGIN_PX, x0 + cx:x1 + cx], 0, None)
        for agent in agents:
            agent.paint(canvas, cmask, origin, t)
        paint_ugv(canvas, origin, ugv_world[i], float(ugv_heading[i]), cfg)
        canvas *= shade[..., None]
        H_crop = H_fw[i] @ np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], np.float64)
        img = np.asarray(cv2.warpPerspective(canvas, H_crop, (w, h), flags=cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_REFLECT), dtype=np.float32)
        fmask = np.asarray(cv2.warpPerspective(cmask, H_crop, (w, h), flags=cv2.INTER_NEAREST,
                                               borderMode=cv2.BORDER_REFLECT), dtype=np.uint8)
        img *= (np.float32(gains[i]) * tint[i]) * vignette
        if blur[i] > 0.05:
            img = np.asarray(cv2.GaussianBlur(img, (0, 0), float(blur[i])), dtype=np.float32)
        nrng = np.random.default_rng(int(noise_seeds[i]))
        img += nrng.standard_normal(size=img.shape, dtype=np.float32) * np.float32(cfg.noise_sigma)
        img8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        fid = frame_ids[i]
        img_path = out / "frames" / f"{fid}.{ext}"
        _encode(img_path, cv2.cvtColor(img8, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if ext == "jpg" else None)
        _png(out / GT_DIR / "masks" / f"{fid}.png", fmask)

        centre_w = apply_homography(H_wf[i], [[(w - 1) / 2, (h - 1) / 2]])[0]
        up = apply_homography(H_wf[i], [[(w - 1) / 2, 0.0]])[0] - centre_w
        heading = float(np.rad2deg(np.arctan2(up[0], -up[1])) % 360.0)
        scale = float(np.sqrt(abs(np.linalg.det(H_wf[i][:2, :2]))))
        frames.append(Frame(fid, img_path, t,
                            lat=round(lat0 - centre_w[1] * cfg.gsd_m / m_per_deg_lat, 8),
                            lon=round(lon0 + centre_w[0] * cfg.gsd_m / m_per_deg_lon, 8),
                            alt_m=round(cfg.altitude_m * scale, 3), heading_deg=round(heading, 3),
                            width=w, height=h))

        if i in annotated or cfg.label_all_frames:
            shapes = []
            for obj in objects:
                for poly in _project_polygon(obj.polygon, H_fw[i], frame_box):
                    shapes.append({"label": obj.label, "points": poly, "shape_type": "polygon"})
            for agent in agents:
                for poly in _project_polygon(agent.outline(t), H_fw[i], frame_box):
                    shapes.append({"label": agent.label, "points": poly, "shape_type": "polygon"})
            if frame_box.contains(shapely.Point(ugv_frame[i])):
                shapes.append({"label": "ugv", "points": np.round(ugv_frame[i][None], 2),
                               "shape_type": "point"})
            write_labelme(out / "labels" / f"{fid}.json", shapes, f"../frames/{fid}.{ext}", h, w)

        if i in annotated:
            tf = np.linspace(t, t + cfg.lookahead_s, 4 * look_frames + 1)
            fut_world, _ = motion.ugv_pose(trail, tf)
            fut = apply_homography(H_fw[i], fut_world)
            # an annotator draws inside the image: stop where the route would leave it
            inside = (fut[:, 0] >= 2) & (fut[:, 0] <= w - 3) & (fut[:, 1] >= 2) & (fut[:, 1] <= h - 3)
            last = len(fut) if inside.all() else max(int(np.argmin(inside)), 2)
            fut = fut[:last]
            start = ugv_frame[i]
            g1 = forward_guide(fut, guide_rng)
            guides.append(PathGuide.from_points(fid, 1, g1, {"horizon_s": round(tf[last - 1] - t, 6)}))
            alts = alternative_guides(fmask, start, [fut[-1]], cfg.n_alternatives, guide_rng,
                                      clearance_px=clearance_px)
            for k, path in enumerate(alts, start=2):
                guides.append(PathGuide.from_points(fid, k, path))

    write_flight(out, cfg.flight_name, frames, gsd_m=cfg.gsd_m,
                 camera={"width": w, "height": h, "model": "synthetic pinhole (homography)"},
                 pathguides=guides,
                 ugv_xy={frame_ids[i]: ugv_frame[i] for i in range(n)
                         if frame_box.contains(shapely.Point(ugv_frame[i]))},
                 ugv_source="ground_truth",
                 extra_meta={"synthetic": {"seed": cfg.seed, "generator": "scenes.synthetic"}})

    hom: dict[str, Any] = {
        "convention": "H_frame_from_world maps world-mosaic pixels (x, y, 1) to frame pixels; "
                      "H_world_from_frame is its inverse; H_ref_from_cur maps frame 'cur' (t+1) "
                      "pixels into frame 'ref' (t). All normalised so H[2][2] = 1.",
        "frames": {fid: {"H_frame_from_world": H_fw[i].tolist(),
                         "H_world_from_frame": H_wf[i].tolist()} for i, fid in enumerate(frame_ids)},
        "pairs": [],
    }
    for i in range(n - 1):
        H = H_fw[i] @ H_wf[i + 1]
        hom["pairs"].append({"ref": frame_ids[i], "cur": frame_ids[i + 1],
                             "H_ref_from_cur": (H / H[2, 2]).tolist()})
    write_json(out / GT_DIR / "homographies.json", hom)
    rows = ["frame_id,timestamp_s,x_px,y_px,world_x,world_y,heading_deg,inside"]
    for i, fid in enumerate(frame_ids):
        in_frame = bool(frame_box.contains(shapely.Point(ugv_frame[i])))
        rows.append(f"{fid},{float(times[i])!r},{float(ugv_frame[i, 0])!r},{float(ugv_frame[i, 1])!r},"
                    f"{float(ugv_world[i, 0])!r},{float(ugv_world[i, 1])!r},"
                    f"{float(np.rad2deg(ugv_heading[i])):.4f},{int(in_frame)}")
    atomic_write_text(out / GT_DIR / "ugv_gt.csv", "\n".join(rows) + "\n")
    _encode(out / GT_DIR / "world.png",
            cv2.cvtColor(np.clip(np.rint(rgb_world), 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    _png(out / GT_DIR / "world_mask.png", mask_world)
    counts: dict[str, int] = {}
    for obj in objects:
        counts[obj.label] = counts.get(obj.label, 0) + 1
    for agent in agents:
        counts[agent.label] = counts.get(agent.label, 0) + 1
    write_json(out / GT_DIR / "scene.json", {
        "config": dataclasses.asdict(cfg),
        "classes": list(CLASSES.names),
        "world_size_px": [int(world_w), int(world_h)],
        "world_gsd_m": cfg.gsd_m,
        "object_counts": counts,
        "moving_agents": sum(1 for a in agents if a.moving),
        "annotated_frames": [frame_ids[i] for i in annotated],
        "ugv_size_m": [1.0, 0.7],
        "generation_s": round(time.perf_counter() - t_start, 3),
    })
