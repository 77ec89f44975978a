"""`generate_flight`: write the synthetic sample flight in the real-flight layout plus ground truth.

Output (``out_dir``)::

    flight.json, frames.csv, frames/<id>.jpg, labels/<id>.json, pathguides.json, ugv.csv

The world is simulated frame by frame, causally:

* the UGV drives itself (:mod:`scenes.synthetic.drive`): every ``operator_every_s`` the
  operator draws, on the frame of that moment, the route it is to drive next (an
  :class:`~scenes.synthetic.annotator.AnnotatorStyle` of its own, towards the trail point
  ``lookahead_s`` of cruising ahead), and a pure-pursuit controller with speed, turn-rate
  and acceleration limits, actuation lag, slip, reactive avoidance of people and animals
  and a safety layer follows it; its true pose is logged at every control step;
* the camera tracks the UGV's progress along the trail (:class:`~scenes.synthetic.camera.
  CameraRig`), so frame ``t`` depends on nothing after ``t``;
* at every planning frame a member of the labelling team (``annotators``, by weight) draws
  the five PathGuides from that frame alone: PathGuide 1 towards where they guess the UGV
  heads (the trail point their guess of ``lookahead_s`` ahead), 2..5 towards alternative
  free targets. Its entry carries ``"horizon_s"`` (the seconds of cruising it aims at) and
  ``"annotator"``. Nothing is drawn from the future track, so the executed track differs
  from PathGuide 1 for the physical reasons above.

``ugv.csv`` lists the frames in which the UGV is inside the image.
    ground_truth/
      homographies.json  {"convention": ..., "frames": {id: {"H_frame_from_world": 3x3,
                          "H_world_from_frame": 3x3}}, "pairs": [{"ref": id_t, "cur": id_t+1,
                          "H_ref_from_cur": 3x3}, ...]}
      ugv_gt.csv         frame_id,timestamp_s,x_px,y_px,world_x,world_y,heading_deg,inside
      drive.csv          t_s,world_x,world_y,heading_rad,speed_mps,turn_rate_rad_s per control step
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
import shapely.affinity
from numpy.typing import NDArray
from shapely.geometry import LineString, Polygon, box
from shapely.geometry.base import BaseGeometry
from tqdm import tqdm

from scenes.coords import apply_homography
from scenes.errors import ConfigError, DataFormatError
from scenes.flight import write_flight
from scenes.frames import Frame
from scenes.io import atomic_write_text, write_json
from scenes.labelme import write_labelme
from scenes.pathguides import PathGuide
from scenes.synthetic import textures as tx
from scenes.synthetic.agents import paint_ugv, place_agents, place_crossers
from scenes.synthetic.annotator import AnnotatorStyle, draw_clear_guide, draw_guide, pick_style
from scenes.synthetic.camera import CameraRig, Trail, frame_corners, make_trail
from scenes.synthetic.config import SyntheticConfig
from scenes.synthetic.drive import Controller, RobotState
from scenes.synthetic.guides import alternative_guides, free_distance, sample_field
from scenes.synthetic.world import CLASSES, build_static
from scenes.trajectory import resample_polyline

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
        if part.area < 0.25:  # slivers at the frame border still carry their class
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


def _world_layout(cfg: SyntheticConfig, trail: Trail, rig: CameraRig, s_lo: float, s_hi: float
                  ) -> tuple[NDArray[np.float64], tuple[int, int], BaseGeometry]:
    """(offset, world shape, coverage): the corridor the camera can see while it tracks the
    trail between arc lengths ``s_lo`` and ``s_hi``, laid out on the world mosaic."""
    keep = (trail.s >= s_lo) & (trail.s <= s_hi + rig.lead)
    corridor = LineString(trail.xy[keep][::4]).buffer(rig.reach_px())
    x0, y0, x1, y1 = corridor.bounds
    offset = _MARGIN_PX - np.floor(np.array([x0, y0]))
    shape = (int(np.ceil(y1 - y0)) + 2 * _MARGIN_PX, int(np.ceil(x1 - x0)) + 2 * _MARGIN_PX)
    return offset, shape, shapely.affinity.translate(corridor, float(offset[0]), float(offset[1]))


def _target_on_trail(trail: Trail, H_fw: NDArray[np.float64], s_from: float, ahead_px: float,
                     free: NDArray[np.float32], clearance_px: float, margin: float = 3.0
                     ) -> tuple[NDArray[np.float64], float] | None:
    """A goal on the trail: the point ``ahead_px`` beyond ``s_from`` (or beside it, when an
    obstacle is there), pulled back along the trail until it lies inside the image and
    ``clearance_px`` from obstacles (``free``: the frame's obstacle distance); (frame px, arc
    length) or None when no point is."""
    h, w = free.shape
    reach = trail.half_width_px + 2 * clearance_px
    sideways = [0.0] + [sgn * d for d in np.arange(4.0, reach, 4.0) for sgn in (1.0, -1.0)]
    for s in np.arange(s_from + ahead_px, s_from + 0.1 * ahead_px, -4.0):
        ang = float(trail.tangent_angle(s))
        normal = np.array([-np.sin(ang), np.cos(ang)])
        for off in sideways:  # a rock on the spot: the person clicks beside it
            p = apply_homography(H_fw, (trail.at(s) + off * normal)[None])[0]
            if margin <= p[0] <= w - 1 - margin and margin <= p[1] <= h - 1 - margin \
                    and sample_field(free, p[None])[0] >= clearance_px:
                return p, float(s)
    return None


def _styled(path: NDArray[np.float64], mask: NDArray[np.uint8], style: AnnotatorStyle,
            rng: np.random.Generator, px_per_m: float, clearance_px: float) -> NDArray[np.float64]:
    """An alternative PathGuide re-clicked by ``style``; the clean sketch when the person's
    version would come closer than ``clearance_px`` to an obstacle."""
    dist = free_distance(mask)
    h, w = mask.shape
    for _ in range(3):
        drawn = draw_guide(mask, path[0], path[-1], style, rng, px_per_m=px_per_m, route=path)
        dense = resample_polyline(drawn, max(64, int(np.hypot(*(path[-1] - path[0])))))
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
        away = s > 3 * clearance_px
        inside = np.all((dense[:, 0] >= 0) & (dense[:, 0] <= w - 1) & (dense[:, 1] >= 0) & (dense[:, 1] <= h - 1))
        if inside and away.any() and sample_field(dist, dense[away]).min() >= clearance_px:
            return drawn
    return path


def _generate(out: Path, cfg: SyntheticConfig, progress: bool) -> None:
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()
    w, h = cfg.width, cfg.height
    n = cfg.n_frames
    times = np.arange(n) / cfg.fps
    px_per_m = 1.0 / cfg.gsd_m
    cruise_px = cfg.px(min(cfg.ugv_speed_mps, cfg.robot.max_speed_mps))
    travel = 1.1 * cruise_px * times[-1]
    s0 = 0.75 * w
    trail = make_trail(cfg, s0 + travel + (cfg.camera_lead + 1.2) * w + cruise_px * cfg.lookahead_s, rng)
    rig = CameraRig(cfg, trail, n, rng)
    offset, shape, coverage = _world_layout(cfg, trail, rig, s0 - 0.25 * w, s0 + travel)
    trail = trail.shifted(offset)
    rig.trail = trail

    rgb_world, mask_world, objects, placer = build_static(cfg, shape, trail, coverage, rng, start_s=s0)
    agents = place_agents(cfg, placer, float(times[-1]), rng)
    agents += place_crossers(cfg, placer, trail, (s0 + 0.1 * travel, s0 + 0.9 * travel), rng)
    clouds = tx.smooth_noise((shape[0] + 2 * _MARGIN_PX, shape[1] + 2 * _MARGIN_PX + int(times[-1] * 8)),
                             max(w, h) * 0.6, rng)
    wind_px_s = 6.0
    frame_ids = [f"f{i:04d}" for i in range(n)]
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
    robot_rng = np.random.default_rng(rng.integers(2**31))
    operator_rng = np.random.default_rng(rng.integers(2**31))

    lethal_dist = cv2.distanceTransform((mask_world == 0).astype(np.uint8), cv2.DIST_L2, 5)
    radii = np.array([a.radius_px for a in agents], dtype=np.float64)

    def agents_at(t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if not agents:
            return np.zeros((0, 2)), radii
        return np.stack([a.position(t) for a in agents]), radii

    controller = Controller(cfg.robot, px_per_m, cfg.ugv_speed_mps, lethal_dist, agents_at, robot_rng)
    robot = RobotState(trail.at(s0), float(trail.tangent_angle(s0)))
    s_robot = s_track = s0
    t_command = -np.inf
    follow = 1.0 - float(np.exp(-1.0 / (cfg.fps * 1.5)))  # the camera operator's 1.5 s smoothing
    dt = 1.0 / (cfg.fps * cfg.robot.steps_per_frame)

    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / GT_DIR / "masks").mkdir(parents=True, exist_ok=True)
    frames: list[Frame] = []
    guides: list[PathGuide] = []
    H_wf = np.empty((n, 3, 3))
    H_fw = np.empty((n, 3, 3))
    ugv_world = np.empty((n, 2))
    ugv_heading = np.empty(n)
    drive_log: list[list[float]] = []
    lat0, lon0 = 47.0, 8.0
    m_per_deg_lat = 111_320.0
    m_per_deg_lon = m_per_deg_lat * np.cos(np.deg2rad(lat0))
    clearance_px = cfg.guide_clearance_m / cfg.gsd_m
    # the operator knows the UGV's size and keeps its route that far from obstacles
    operator_clearance_px = max(clearance_px, cfg.px(cfg.robot.body_radius_m + 0.35))
    for i in tqdm(range(n), desc="synthetic frames", disable=not progress):
        t = float(times[i])
        s_robot = trail.project(robot.xy, s_robot)
        s_track = s_robot if i == 0 else s_track + follow * (s_robot - s_track)
        H_wf[i] = rig.H_world_from_frame(i, s_track)
        H_fw[i] = np.linalg.inv(H_wf[i])
        H_fw[i] /= H_fw[i, 2, 2]
        ugv_world[i], ugv_heading[i] = robot.xy, robot.heading
        corners_w = apply_homography(H_wf[i], frame_corners(w, h))
        x0, y0 = np.floor(corners_w.min(axis=0)).astype(int) - 4
        x1, y1 = np.ceil(corners_w.max(axis=0)).astype(int) + 5
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, shape[1]), min(y1, shape[0])
        canvas = rgb_world[y0:y1, x0:x1].copy()
        cmask = mask_world[y0:y1, x0:x1].copy()
        origin = (float(x0), float(y0))
        cx = _MARGIN_PX + int(wind_px_s * t)
        shade = 1.0 - cfg.lighting * np.clip(clouds[y0 + _MARGIN_PX:y1 + _MARGIN_PX, x0 + cx:x1 + cx], 0, None)
        for agent in agents:
            agent.paint(canvas, cmask, origin, t)
        paint_ugv(canvas, origin, robot.xy, robot.heading, cfg)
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
        ugv_px = apply_homography(H_fw[i], robot.xy[None])[0]

        if i in annotated or cfg.label_all_frames:
            shapes = []
            for obj in objects:
                for poly in _project_polygon(obj.polygon, H_fw[i], frame_box):
                    shapes.append({"label": obj.label, "points": poly, "shape_type": "polygon"})
            for agent in agents:
                for poly in _project_polygon(agent.outline(t), H_fw[i], frame_box):
                    shapes.append({"label": agent.label, "points": poly, "shape_type": "polygon"})
            if frame_box.contains(shapely.Point(ugv_px)):
                shapes.append({"label": "ugv", "points": np.round(ugv_px[None], 2),
                               "shape_type": "point"})
            write_labelme(out / "labels" / f"{fid}.json", shapes, f"../frames/{fid}.{ext}", h, w)

        # Everyone looks at this frame only: the UGV, the trail ahead, the obstacles now.
        horizon = cruise_px * cfg.lookahead_s

        def trail_in_frame(s_goal: float, s_from: float = s_robot,
                           H: NDArray[np.float64] = H_fw[i]) -> NDArray[np.float64]:
            keep = (trail.s >= s_from - 40) & (trail.s <= s_goal + 40)
            return apply_homography(H, trail.xy[keep][::2])

        free = free_distance(fmask) if (i in annotated or controller.idle
                                        or t - t_command >= cfg.operator_every_s - 1e-9) else None
        if free is not None and (controller.idle or t - t_command >= cfg.operator_every_s - 1e-9):
            cmd = _target_on_trail(trail, H_fw[i], s_robot, horizon, free, operator_clearance_px)
            if cmd is not None:  # the operator commands the UGV's next route
                route = draw_clear_guide(fmask, ugv_px, cmd[0], cfg.operator, operator_rng, px_per_m=px_per_m,
                                         trail_xy=trail_in_frame(cmd[1]), clearance_px=operator_clearance_px)
                controller.set_route(apply_homography(H_wf[i], route))
                t_command = t
        if i in annotated:
            assert free is not None
            style = pick_style(cfg.annotators, guide_rng)
            guess = horizon * max(0.3, 1.0 + guide_rng.normal(0.0, style.distance_guess_sd))
            goal = _target_on_trail(trail, H_fw[i], s_robot, guess, free, clearance_px)
            if goal is not None:  # a member of the labelling team draws the five PathGuides
                target, s_goal = goal
                g1 = draw_clear_guide(fmask, ugv_px, target, style, guide_rng, px_per_m=px_per_m,
                                trail_xy=trail_in_frame(s_goal), clearance_px=clearance_px)
                guides.append(PathGuide.from_points(fid, 1, g1, {
                    "horizon_s": round((s_goal - s_robot) / cruise_px, 6), "annotator": style.name}))
                alts = alternative_guides(fmask, ugv_px, [target], cfg.n_alternatives, guide_rng,
                                          clearance_px=clearance_px)
                for k, path in enumerate(alts, start=2):
                    drawn = _styled(path, fmask, style, guide_rng, px_per_m, clearance_px)
                    guides.append(PathGuide.from_points(fid, k, drawn, {"annotator": style.name}))
        for k in range(cfg.robot.steps_per_frame):
            robot = controller.step(robot, t + k * dt, dt)
            drive_log.append([t + (k + 1) * dt, float(robot.xy[0]), float(robot.xy[1]), robot.heading,
                              robot.v / px_per_m, robot.omega])
    ugv_frame = np.stack([apply_homography(H_fw[i], ugv_world[i][None])[0] for i in range(n)])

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
    atomic_write_text(out / GT_DIR / "drive.csv", "t_s,world_x,world_y,heading_rad,speed_mps,turn_rate_rad_s\n"
                      + "".join(",".join(f"{v:.6f}" for v in row) + "\n" for row in drive_log))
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
        "world_size_px": [int(shape[1]), int(shape[0])],
        "world_gsd_m": cfg.gsd_m,
        "object_counts": counts,
        "moving_agents": sum(1 for a in agents if a.moving),
        "robot_blocked_steps": controller.blocked_steps,
        "annotated_frames": [frame_ids[i] for i in annotated],
        "ugv_size_m": [1.0, 0.7],
        "generation_s": round(time.perf_counter() - t_start, 3),
    })
