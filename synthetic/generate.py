"""`generate_flight`: write the synthetic sample flight in the real-flight layout plus ground truth.

Output (``out_dir``)::

    flight.json, frames.csv, frames/<id>.jpg, labels/<id>.json, pathguides.json, ugv.csv

The world is simulated frame by frame, causally (:class:`FlightSimulator`, one
:meth:`~FlightSimulator.step` per frame):

* the UGV drives itself (:mod:`synthetic.drive`): every ``operator_every_s`` the
  operator draws, on the frame of that moment, the route it is to drive next (an
  :class:`~synthetic.annotator.AnnotatorStyle` of its own, towards the trail point
  ``lookahead_s`` of cruising ahead), and a pure-pursuit controller with speed, turn-rate
  and acceleration limits, actuation lag, slip, reactive avoidance of people and animals
  and a safety layer follows it; its true pose is logged at every control step;
* the camera tracks the UGV's progress along the trail (:class:`~synthetic.camera.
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

from ingest.writer import write_flight, write_labelme
from scenes.coords import apply_homography
from scenes.errors import ConfigError, DataFormatError
from scenes.frames import Frame
from scenes.io import atomic_write_text, rehomed_os_error, write_json
from scenes.pathguides import PathGuide
from scenes.trajectory import resample_polyline
from synthetic import textures as tx
from synthetic.agents import paint_ugv, place_agents, place_crossers, ugv_footprint
from synthetic.annotator import AnnotatorStyle, draw_clear_guide, draw_guide, pick_style
from synthetic.camera import CameraRig, Trail, frame_corners, make_trail
from synthetic.config import SyntheticConfig
from synthetic.drive import Controller, RobotState
from synthetic.guides import alternative_guides, free_distance, sample_field
from synthetic.world import CLASSES, build_static

GT_DIR = "ground_truth"
_MARGIN_PX = 48
# frame metadata: the world mosaic's top-left lies at 47 N, 8 E
_LAT0, _LON0 = 47.0, 8.0
_M_PER_DEG_LAT = 111_320.0
_M_PER_DEG_LON = _M_PER_DEG_LAT * np.cos(np.deg2rad(_LAT0))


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
    except OSError as err:  # a full disk: name the flight's file, not its scratch copy
        shutil.rmtree(work, ignore_errors=True)
        raise rehomed_os_error(err, work, out) from err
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
    """Simulate the flight into ``out`` (a scratch folder): set up, one step per frame, write."""
    sim = FlightSimulator(out, cfg)
    sim.run(progress)
    sim.finish()


class FlightSimulator:
    """The sample flight as a causal simulation, frame by frame (module docstring).

    A stateful object with a couple of verbs, in the style of an OpenCV tracker::

        sim = FlightSimulator(out, cfg)  # trail, camera rig, world, agents; UGV at the trail start
        while not sim.done:
            sim.step()                   # frame sim.i, then 1/fps s of driving
        sim.finish()                     # flight files and ground_truth/ (module docstring)

    :meth:`step` writes ``frames/<id>`` and ``ground_truth/masks/<id>.png`` at once (and
    ``labels/<id>.json`` on planning frames); :meth:`finish` writes everything else.

    State, in attributes: ``i`` the next frame to simulate; ``clock_s`` the simulation time
    (s; ``i / fps`` between steps); ``robot`` the UGV's true pose (world px, rad) and
    ``controller`` what drives it; ``s_robot`` the UGV's arc length on the trail and
    ``s_track`` the camera operator's smoothed copy of it (world px); ``t_command`` when the
    operator last sent a route (s, ``-inf`` before the first). Logged per frame: ``H_wf`` /
    ``H_fw`` (n, 3, 3), ``ugv_world`` (n, 2) world px, ``ugv_heading`` (n,) rad, ``frames``
    and ``guides``; per control tick: ``drive_log`` rows of ``drive.csv``.
    """

    def __init__(self, out: Path | None, cfg: SyntheticConfig) -> None:
        self.t_start = time.perf_counter()
        self._out, self.cfg = out, cfg
        # one generator for the whole set-up; the draws below come in a fixed order
        self.rng = np.random.default_rng(cfg.seed)
        self.n = cfg.n_frames
        self.times = np.arange(self.n) / cfg.fps
        self.px_per_m = 1.0 / cfg.gsd_m
        self.cruise_px = cfg.px(min(cfg.ugv_speed_mps, cfg.robot.max_speed_mps))
        self._lay_out_trail()
        self._build_world()
        self._schedule_frames()
        self._draw_frame_effects()
        self._start_ugv()
        if out is not None:  # None: the world alone, to drive in again (synthetic.closed_loop)
            (out / "frames").mkdir(parents=True, exist_ok=True)
            (out / GT_DIR / "masks").mkdir(parents=True, exist_ok=True)

    @property
    def out(self) -> Path:
        """The scratch folder the flight is written to (none for a world built to drive in)."""
        if self._out is None:
            raise RuntimeError("this simulator was built without an output folder (the world alone)")
        return self._out

    # -- set-up phases (constructor) ---------------------------------------------------------

    def _lay_out_trail(self) -> None:
        """The trail (long enough for the flight, the camera's lead and the operator's
        ``lookahead_s``), the camera rig, and the world mosaic's layout: ``s0`` the UGV's start
        (arc length, 0.75 frame widths in), ``travel`` (px) a bound on how far it drives,
        ``offset`` / ``shape`` / ``coverage`` the visible corridor on the mosaic."""
        cfg, w = self.cfg, self.cfg.width
        self.travel = 1.1 * self.cruise_px * self.times[-1]
        self.s0 = 0.75 * w
        trail = make_trail(cfg, self.s0 + self.travel + (cfg.camera_lead + 1.2) * w
                           + self.cruise_px * cfg.lookahead_s, self.rng)
        self.rig = CameraRig(cfg, trail, self.n, self.rng)
        self.offset, self.shape, self.coverage = _world_layout(
            cfg, trail, self.rig, self.s0 - 0.25 * w, self.s0 + self.travel)
        self.trail = trail.shifted(self.offset)
        self.rig.trail = self.trail

    def _build_world(self) -> None:
        """The static world (:func:`~synthetic.world.build_static`), the people and animals
        (crossers between 10 % and 90 % of the travel) and the cloud-shadow field, which
        drifts ``wind_px_s`` world px/s to the right."""
        cfg, shape, rng = self.cfg, self.shape, self.rng
        self.rgb_world, self.mask_world, self.objects, placer = build_static(
            cfg, shape, self.trail, self.coverage, rng, start_s=self.s0)
        self.agents = place_agents(cfg, placer, float(self.times[-1]), rng)
        self.agents += place_crossers(cfg, placer, self.trail,
                                      (self.s0 + 0.1 * self.travel, self.s0 + 0.9 * self.travel), rng)
        self.clouds = tx.smooth_noise((shape[0] + 2 * _MARGIN_PX,
                                       shape[1] + 2 * _MARGIN_PX + int(self.times[-1] * 8)),
                                      max(cfg.width, cfg.height) * 0.6, rng)
        self.wind_px_s = 6.0

    def _schedule_frames(self) -> None:
        """Frame ids and the planning frames: every ``annotate_every``-th frame that still has
        ``lookahead_s`` of flight after it (ConfigError when none has)."""
        cfg, n = self.cfg, self.n
        self.frame_ids = [f"f{i:04d}" for i in range(n)]
        look_frames = int(round(cfg.lookahead_s * cfg.fps))
        self.annotated = [i for i in range(0, n, cfg.annotate_every) if i + look_frames <= n - 1]
        if not self.annotated:
            raise ConfigError(f"no frame can carry PathGuides: lookahead_s={cfg.lookahead_s} needs "
                              f"{look_frames + 1} frames at fps={cfg.fps}, got n_frames={n}.",
                              key="n_frames", fix="give more frames or a shorter lookahead_s")

    def _draw_frame_effects(self) -> None:
        """Per-frame camera effects, all drawn up front: the vignette (fixed in the frame),
        exposure ``gains`` (a slow sine, period 25-50 frames), colour ``tint``, Gaussian
        ``blur`` sigma (px) and sensor-noise seeds; then the own generators of the labelling
        team, the UGV and the operator."""
        cfg, n, rng = self.cfg, self.n, self.rng
        w, h = cfg.width, cfg.height
        self.frame_box = box(-0.5, -0.5, w - 0.5, h - 0.5)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) / (w / 2)) ** 2 + ((yy - (h - 1) / 2) / (h / 2)) ** 2
        self.vignette = (1.0 - np.float32(0.35 * cfg.lighting) * r2)[..., None]  # lens fall-off, fixed in the frame
        self.gains = 1.0 + cfg.lighting * 0.6 * np.sin(2 * np.pi * np.arange(n) / rng.uniform(25, 50)
                                                       + rng.uniform(0, 2 * np.pi))
        self.tint = (1.0 + rng.normal(0, 0.015, size=(n, 3))).astype(np.float32)
        self.blur = rng.uniform(*cfg.blur_sigma, size=n)
        self.noise_seeds = rng.integers(0, 2**31, size=n)
        self.guide_rng = np.random.default_rng(rng.integers(2**31))
        self.robot_rng = np.random.default_rng(rng.integers(2**31))
        self.operator_rng = np.random.default_rng(rng.integers(2**31))

    def _start_ugv(self) -> None:
        """The UGV at rest at ``s0`` facing along the trail, its controller (lethal cells: the
        static world's non-background classes), the clearances (px) the operator and the team
        keep, and the empty logs."""
        cfg, n = self.cfg, self.n
        lethal_dist = cv2.distanceTransform((self.mask_world == 0).astype(np.uint8), cv2.DIST_L2, 5)
        self.radii = np.array([a.radius_px for a in self.agents], dtype=np.float64)
        self.controller = Controller(cfg.robot, self.px_per_m, cfg.ugv_speed_mps, lethal_dist,
                                     self.agents_at, self.robot_rng)
        self.robot = RobotState(self.trail.at(self.s0), float(self.trail.tangent_angle(self.s0)))
        self.s_robot = self.s_track = self.s0
        self.t_command = -np.inf
        self.follow = 1.0 - float(np.exp(-1.0 / (cfg.fps * 1.5)))  # the camera operator's 1.5 s smoothing
        self.dt = 1.0 / (cfg.fps * cfg.robot.steps_per_frame)
        self.clearance_px = cfg.guide_clearance_m / cfg.gsd_m
        # the operator knows the UGV's size and keeps its route that far from obstacles
        self.operator_clearance_px = max(self.clearance_px, cfg.px(cfg.robot.body_radius_m + 0.35))
        self.i = 0
        self.clock_s = 0.0
        self.frames: list[Frame] = []
        self.guides: list[PathGuide] = []
        self.H_wf = np.empty((n, 3, 3))
        self.H_fw = np.empty((n, 3, 3))
        self.ugv_world = np.empty((n, 2))
        self.ugv_heading = np.empty(n)
        self.drive_log: list[list[float]] = []

    def agents_at(self, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The moving obstacles at ``t`` s: (M, 2) centres (world px) and (M,) radii (px)."""
        if not self.agents:
            return np.zeros((0, 2)), self.radii
        return np.stack([a.position(t) for a in self.agents]), self.radii

    # -- the verbs ------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """Every frame simulated."""
        return self.i >= self.n

    def step(self) -> int:
        """Simulate frame ``i`` (at ``t = i / fps`` s) and the control ticks up to the next
        frame; returns ``i``. In order: the camera operator tracks the UGV and the rig places
        the camera; the frame and its true mask are rendered and written; on planning frames
        the LabelMe labels; then, from this frame alone, the UGV operator's next route (when
        due) and the team's PathGuides (planning frames); last ``steps_per_frame`` control
        ticks of ``dt = 1 / (fps * steps_per_frame)`` s move the UGV and ``clock_s`` to
        ``(i + 1) / fps``."""
        if self.done:
            raise RuntimeError(f"all {self.n} frames are simulated; call finish().")
        i = self.i
        t = float(self.times[i])
        self._place_camera(i)
        fmask = self._render(i, t)
        self._log_frame(i, t)
        ugv_px = apply_homography(self.H_fw[i], self.robot.xy[None])[0]
        if i in self.annotated or self.cfg.label_all_frames:
            self._write_labels(i, t, ugv_px)
        self._plan(i, t, fmask, ugv_px)
        self._drive(t)
        self.i = i + 1
        return i

    def run(self, progress: bool = False) -> None:
        """:meth:`step` through the remaining frames (a tqdm bar when ``progress``)."""
        for _ in tqdm(range(self.i, self.n), desc="synthetic frames", disable=not progress):
            self.step()

    def finish(self) -> None:
        """Write the flight (``flight.json``, ``frames.csv``, ``pathguides.json``, ``ugv.csv``)
        and ``ground_truth/`` (homographies, UGV track, drive log, world, scene)."""
        if not self.done:
            raise RuntimeError(f"frame {self.i} of {self.n} not simulated yet; step() first.")
        n = self.n
        ugv_frame = np.stack([apply_homography(self.H_fw[i], self.ugv_world[i][None])[0] for i in range(n)])
        inside = [bool(self.frame_box.contains(shapely.Point(ugv_frame[i]))) for i in range(n)]
        self._write_flight(ugv_frame, inside)
        self._write_homographies()
        self._write_tracks(ugv_frame, inside)
        self._write_scene()

    # -- step phases ------------------------------------------------------------------------------

    def _place_camera(self, i: int) -> None:
        """The camera operator follows the UGV's progress along the trail (``s_track``, a
        1.5 s exponential smoothing of ``s_robot``); the rig gives frame ``i``'s homographies
        (normalised, ``H[2, 2] = 1``); the UGV's true pose at the frame is logged."""
        self.s_robot = self.trail.project(self.robot.xy, self.s_robot)
        self.s_track = self.s_robot if i == 0 else self.s_track + self.follow * (self.s_robot - self.s_track)
        self.H_wf[i] = self.rig.H_world_from_frame(i, self.s_track)
        self.H_fw[i] = np.linalg.inv(self.H_wf[i])
        self.H_fw[i] /= self.H_fw[i, 2, 2]
        self.ugv_world[i], self.ugv_heading[i] = self.robot.xy, self.robot.heading

    def _paint_world_crop(self, i: int, t: float
                          ) -> tuple[NDArray[np.float32], NDArray[np.uint8], int, int]:
        """(RGB, mask, x0, y0): the world mosaic under frame ``i``'s footprint (plus 4-5 px),
        with the agents at ``t`` s and the UGV painted in and the cloud shadows applied;
        (x0, y0) is the crop's top-left in world px."""
        cfg, shape = self.cfg, self.shape
        corners_w = apply_homography(self.H_wf[i], frame_corners(cfg.width, cfg.height))
        x0, y0 = np.floor(corners_w.min(axis=0)).astype(int) - 4
        x1, y1 = np.ceil(corners_w.max(axis=0)).astype(int) + 5
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, shape[1]), min(y1, shape[0])
        canvas = self.rgb_world[y0:y1, x0:x1].copy()
        cmask = self.mask_world[y0:y1, x0:x1].copy()
        origin = (float(x0), float(y0))
        cx = _MARGIN_PX + int(self.wind_px_s * t)
        shade = 1.0 - cfg.lighting * np.clip(self.clouds[y0 + _MARGIN_PX:y1 + _MARGIN_PX, x0 + cx:x1 + cx],
                                             0, None)
        for agent in self.agents:
            agent.paint(canvas, cmask, origin, t)
        paint_ugv(canvas, origin, self.robot.xy, self.robot.heading, cfg)
        canvas *= shade[..., None]
        return canvas, cmask, x0, y0

    def _render(self, i: int, t: float) -> NDArray[np.uint8]:
        """Render frame ``i`` at ``t`` s: the world crop warped into the frame (bilinear; the
        mask nearest), then the camera (:meth:`_expose`); writes ``frames/<id>.<ext>`` and
        ``ground_truth/masks/<id>.png``; returns the (h, w) uint8 true class mask."""
        cfg, w, h = self.cfg, self.cfg.width, self.cfg.height
        canvas, cmask, x0, y0 = self._paint_world_crop(i, t)
        H_crop = self.H_fw[i] @ np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], np.float64)
        img = np.asarray(cv2.warpPerspective(canvas, H_crop, (w, h), flags=cv2.INTER_LINEAR,
                                             borderMode=cv2.BORDER_REFLECT), dtype=np.float32)
        fmask = np.asarray(cv2.warpPerspective(cmask, H_crop, (w, h), flags=cv2.INTER_NEAREST,
                                               borderMode=cv2.BORDER_REFLECT), dtype=np.uint8)
        img8 = self._expose(i, img)
        fid, ext = self.frame_ids[i], cfg.image_format
        _encode(self._frame_path(fid), cv2.cvtColor(img8, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality] if ext == "jpg" else None)
        _png(self.out / GT_DIR / "masks" / f"{fid}.png", fmask)
        return fmask

    def _expose(self, i: int, img: NDArray[np.float32]) -> NDArray[np.uint8]:
        """The camera on frame ``i``'s (h, w, 3) float image: gain, tint and vignette, Gaussian
        blur (when its sigma exceeds 0.05 px), sensor noise (``noise_sigma`` grey levels)."""
        img *= (np.float32(self.gains[i]) * self.tint[i]) * self.vignette
        if self.blur[i] > 0.05:
            img = np.asarray(cv2.GaussianBlur(img, (0, 0), float(self.blur[i])), dtype=np.float32)
        nrng = np.random.default_rng(int(self.noise_seeds[i]))
        img += nrng.standard_normal(size=img.shape, dtype=np.float32) * np.float32(self.cfg.noise_sigma)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _frame_path(self, fid: str) -> Path:
        return self.out / "frames" / f"{fid}.{self.cfg.image_format}"

    def _log_frame(self, i: int, t: float) -> None:
        """Frame ``i``'s metadata, as a real flight's SRT gives it: the frame centre as
        lat/lon (the world's top-left at 47 N, 8 E), altitude from the scale, heading of the
        image's up direction (degrees clockwise from world up)."""
        cfg, w, h = self.cfg, self.cfg.width, self.cfg.height
        H_wf = self.H_wf[i]
        centre_w = apply_homography(H_wf, [[(w - 1) / 2, (h - 1) / 2]])[0]
        up = apply_homography(H_wf, [[(w - 1) / 2, 0.0]])[0] - centre_w
        heading = float(np.rad2deg(np.arctan2(up[0], -up[1])) % 360.0)
        scale = float(np.sqrt(abs(np.linalg.det(H_wf[:2, :2]))))
        fid = self.frame_ids[i]
        self.frames.append(Frame(fid, self._frame_path(fid), t,
                                 lat=round(_LAT0 - centre_w[1] * cfg.gsd_m / _M_PER_DEG_LAT, 8),
                                 lon=round(_LON0 + centre_w[0] * cfg.gsd_m / _M_PER_DEG_LON, 8),
                                 alt_m=round(cfg.altitude_m * scale, 3), heading_deg=round(heading, 3),
                                 width=w, height=h))

    def _write_labels(self, i: int, t: float, ugv_px: NDArray[np.float64]) -> None:
        """``labels/<id>.json``: every object's and agent's polygon clipped to frame ``i``, and
        the UGV as the rectangle a person draws round it (axis-aligned, chassis and wheels)
        when it is wholly inside the frame, else as a point when its centre is."""
        cfg, fid, H_fw = self.cfg, self.frame_ids[i], self.H_fw[i]
        shapes = []
        for obj in self.objects:
            for poly in _project_polygon(obj.polygon, H_fw, self.frame_box):
                shapes.append({"label": obj.label, "points": poly, "shape_type": "polygon"})
        for agent in self.agents:
            for poly in _project_polygon(agent.outline(t), H_fw, self.frame_box):
                shapes.append({"label": agent.label, "points": poly, "shape_type": "polygon"})
        box = apply_homography(H_fw, ugv_footprint(self.robot.xy, self.robot.heading, cfg))
        if self.frame_box.contains(shapely.MultiPoint(box)):
            # centred on the UGV (its position, as in ugv.csv), as wide as its footprint
            half = np.abs(box - ugv_px).max(axis=0)
            corners = np.array([ugv_px - half, ugv_px + half])
            shapes.append({"label": "ugv", "points": np.round(corners, 2), "shape_type": "rectangle"})
        elif self.frame_box.contains(shapely.Point(ugv_px)):
            shapes.append({"label": "ugv", "points": np.round(ugv_px[None], 2), "shape_type": "point"})
        write_labelme(self.out / "labels" / f"{fid}.json", shapes, f"../frames/{fid}.{cfg.image_format}",
                      cfg.height, cfg.width)

    def _plan(self, i: int, t: float, fmask: NDArray[np.uint8], ugv_px: NDArray[np.float64]) -> None:
        """Everyone looks at this frame only: the UGV, the trail ahead, the obstacles now. The
        operator sends a new route when the UGV is idle or ``operator_every_s`` has passed
        since the last; on a planning frame a member of the team draws the PathGuides."""
        due = self.controller.idle or t - self.t_command >= self.cfg.operator_every_s - 1e-9
        planning = i in self.annotated
        if not (due or planning):
            return
        free = free_distance(fmask)
        if due:
            self._command(i, t, fmask, ugv_px, free)
        if planning:
            self._annotate(i, fmask, ugv_px, free)

    @property
    def horizon_px(self) -> float:
        """The operator's horizon: ``lookahead_s`` of cruising (world px)."""
        return self.cruise_px * self.cfg.lookahead_s

    def _trail_in_frame(self, i: int, s_goal: float) -> NDArray[np.float64]:
        """The trail from the UGV to ``s_goal`` (40 px either side) in frame ``i``'s pixels."""
        trail = self.trail
        keep = (trail.s >= self.s_robot - 40) & (trail.s <= s_goal + 40)
        return apply_homography(self.H_fw[i], trail.xy[keep][::2])

    def _command(self, i: int, t: float, fmask: NDArray[np.uint8], ugv_px: NDArray[np.float64],
                 free: NDArray[np.float32]) -> None:
        """The operator commands the UGV's next route: drawn on frame ``i`` from the UGV to the
        trail point ``horizon_px`` ahead (pulled back into the image), ``operator_clearance_px``
        from obstacles; no route when no such point is."""
        cfg = self.cfg
        cmd = _target_on_trail(self.trail, self.H_fw[i], self.s_robot, self.horizon_px, free,
                               self.operator_clearance_px)
        if cmd is not None:
            route = draw_clear_guide(fmask, ugv_px, cmd[0], cfg.operator, self.operator_rng,
                                     px_per_m=self.px_per_m, trail_xy=self._trail_in_frame(i, cmd[1]),
                                     clearance_px=self.operator_clearance_px)
            self.controller.set_route(apply_homography(self.H_wf[i], route))
            self.t_command = t

    def _annotate(self, i: int, fmask: NDArray[np.uint8], ugv_px: NDArray[np.float64],
                  free: NDArray[np.float32]) -> None:
        """A member of the labelling team (by weight) draws the five PathGuides on frame ``i``:
        1 towards the trail point of their guess of the horizon, 2.. towards alternative free
        targets, each ``clearance_px`` from obstacles."""
        cfg, rng, fid = self.cfg, self.guide_rng, self.frame_ids[i]
        style = pick_style(cfg.annotators, rng)
        guess = self.horizon_px * max(0.3, 1.0 + rng.normal(0.0, style.distance_guess_sd))
        goal = _target_on_trail(self.trail, self.H_fw[i], self.s_robot, guess, free, self.clearance_px)
        if goal is None:
            return
        target, s_goal = goal
        g1 = draw_clear_guide(fmask, ugv_px, target, style, rng, px_per_m=self.px_per_m,
                              trail_xy=self._trail_in_frame(i, s_goal), clearance_px=self.clearance_px)
        self.guides.append(PathGuide.from_points(fid, 1, g1, {
            "horizon_s": round((s_goal - self.s_robot) / self.cruise_px, 6), "annotator": style.name}))
        alts = alternative_guides(fmask, ugv_px, [target], cfg.n_alternatives, rng,
                                  clearance_px=self.clearance_px)
        for k, path in enumerate(alts, start=2):
            drawn = _styled(path, fmask, style, rng, self.px_per_m, self.clearance_px)
            self.guides.append(PathGuide.from_points(fid, k, drawn, {"annotator": style.name}))

    def _drive(self, t: float) -> None:
        """``steps_per_frame`` control ticks of ``dt`` s from ``t``: the controller moves the
        UGV and each tick's pose, speed (m/s) and turn rate (rad/s) is logged."""
        dt, k_px = self.dt, self.px_per_m
        for k in range(self.cfg.robot.steps_per_frame):
            self.robot = robot = self.controller.step(self.robot, t + k * dt, dt)
            self.drive_log.append([t + (k + 1) * dt, float(robot.xy[0]), float(robot.xy[1]), robot.heading,
                                   robot.v / k_px, robot.omega])
        self.clock_s = self.drive_log[-1][0]

    # -- finish phases -------------------------------------------------------------------------------

    def _write_flight(self, ugv_frame: NDArray[np.float64], inside: list[bool]) -> None:
        """The real-flight layout: frames, PathGuides, and the UGV where it is in the image."""
        cfg = self.cfg
        write_flight(self.out, cfg.flight_name, self.frames, gsd_m=cfg.gsd_m,
                     camera={"width": cfg.width, "height": cfg.height, "model": "synthetic pinhole (homography)"},
                     pathguides=self.guides,
                     ugv_xy={self.frame_ids[i]: ugv_frame[i] for i in range(self.n) if inside[i]},
                     ugv_source="ground_truth",
                     extra_meta={"synthetic": {"seed": cfg.seed, "generator": "synthetic"}})

    def _write_homographies(self) -> None:
        """``ground_truth/homographies.json`` (conventions in the module docstring)."""
        ids, H_fw, H_wf = self.frame_ids, self.H_fw, self.H_wf
        hom: dict[str, Any] = {
            "convention": "H_frame_from_world maps world-mosaic pixels (x, y, 1) to frame pixels; "
                          "H_world_from_frame is its inverse; H_ref_from_cur maps frame 'cur' (t+1) "
                          "pixels into frame 'ref' (t). All normalised so H[2][2] = 1.",
            "frames": {fid: {"H_frame_from_world": H_fw[i].tolist(),
                             "H_world_from_frame": H_wf[i].tolist()} for i, fid in enumerate(ids)},
            "pairs": [],
        }
        for i in range(self.n - 1):
            H = H_fw[i] @ H_wf[i + 1]
            hom["pairs"].append({"ref": ids[i], "cur": ids[i + 1], "H_ref_from_cur": (H / H[2, 2]).tolist()})
        write_json(self.out / GT_DIR / "homographies.json", hom)

    def _write_tracks(self, ugv_frame: NDArray[np.float64], inside: list[bool]) -> None:
        """``ground_truth/ugv_gt.csv`` (per frame) and ``ground_truth/drive.csv`` (per tick)."""
        gt = self.out / GT_DIR
        rows = ["frame_id,timestamp_s,x_px,y_px,world_x,world_y,heading_deg,inside"]
        for i, fid in enumerate(self.frame_ids):
            rows.append(f"{fid},{float(self.times[i])!r},{float(ugv_frame[i, 0])!r},{float(ugv_frame[i, 1])!r},"
                        f"{float(self.ugv_world[i, 0])!r},{float(self.ugv_world[i, 1])!r},"
                        f"{float(np.rad2deg(self.ugv_heading[i])):.4f},{int(inside[i])}")
        atomic_write_text(gt / "ugv_gt.csv", "\n".join(rows) + "\n")
        atomic_write_text(gt / "drive.csv", "t_s,world_x,world_y,heading_rad,speed_mps,turn_rate_rad_s\n"
                          + "".join(",".join(f"{v:.6f}" for v in row) + "\n" for row in self.drive_log))

    def _write_scene(self) -> None:
        """``ground_truth/world.png``, ``world_mask.png`` and ``scene.json``."""
        cfg, gt = self.cfg, self.out / GT_DIR
        _encode(gt / "world.png",
                cv2.cvtColor(np.clip(np.rint(self.rgb_world), 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        _png(gt / "world_mask.png", self.mask_world)
        counts: dict[str, int] = {}
        for obj in self.objects:
            counts[obj.label] = counts.get(obj.label, 0) + 1
        for agent in self.agents:
            counts[agent.label] = counts.get(agent.label, 0) + 1
        write_json(gt / "scene.json", {
            "config": dataclasses.asdict(cfg),
            "classes": list(CLASSES.names),
            "world_size_px": [int(self.shape[1]), int(self.shape[0])],
            "world_gsd_m": cfg.gsd_m,
            "object_counts": counts,
            "moving_agents": sum(1 for a in self.agents if a.moving),
            "robot_blocked_steps": self.controller.blocked_steps,
            "annotated_frames": [self.frame_ids[i] for i in self.annotated],
            "ugv_size_m": [1.0, 0.7],
            "generation_s": round(time.perf_counter() - self.t_start, 3),
        })
