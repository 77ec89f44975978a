"""Closed loop: drive a method's path with the sample world's own UGV (the experiment the
paper could not run, docs/ARCHITECTURE.md "Closed loop").

The paper compares planned paths with the one path the UGV drove (open loop). Here a
method's path is *executed*: its waypoints (the planning frame's pixels) are mapped to the
ground through the frame's true homography and handed to the same pure-pursuit
:class:`~synthetic.drive.Controller`, dynamics, slip and safety layer that drove the flight,
starting from the UGV's true pose at the planning frame, with the world's people and animals
moving as they did. The simulation runs, one control tick (``1 / (fps * steps_per_frame)``
s) at a time, until one of:

* ``reached``: the UGV's centre is within ``goal_radius_m`` of the query's target;
* ``ended``: the route is driven to its end (or no route is left) away from the target;
* ``stuck``: it moved less than ``stuck_m`` over the last ``stuck_s`` seconds;
* ``timeout``: ``max(timeout_min_s, timeout_factor * straight-line distance / cruise)``.

A path that cannot be executed at all (no path, a waypoint outside its frame, a route off
the world) is ``invalid`` with the reason, never dropped. Only ``reached`` is a success.

**Replanning** (``mode: replan``): every ``replan_every_s`` seconds, and whenever the route
is used up, the method plans again on the *current view*: a north-up crop of the world at
that moment (its true classes, the agents where they are), framing the UGV and the target
with ``view_margin_m`` round them (:meth:`LoopWorld.view`). The method itself is a callable
(:data:`Replanner`) built by the caller, so this module needs no planner; a failed replan
keeps the previous route and is logged as an event.

**Metrics** (:func:`loop_metrics`, per execution): success; ``interventions``: episodes in
which the safety layer overrode the commanded step because it led within the body radius of
a lethal cell (overrides less than 1 s apart are one episode); ``collisions``: episodes in
which the moving UGV's body disc still overlapped a lethal cell or an agent's disc by more
than ``contact_m`` (the safety layer lets a robot already too close squeeze along an edge;
an agent walking into a standing UGV is not counted; episodes less than 1 s apart are one;
``collisions_static`` / ``collisions_agent`` split them);
``time_to_goal_s``; ``stops``: standstills (below ``stop_speed_mps``) of at least
``stop_min_s`` before the end; ``length_ratio``: driven length over the straight line from
the start to the goal circle (start-target distance less ``goal_radius_m``); ``min_clearance_m``: the smallest gap between the body and any obstacle or
agent (negative: overlap); ``progress``: the share of the start-target distance closed at
the end (1 at the target, negative when it ended further away).

Every random draw (slip, heading noise) comes from a generator seeded by ``(seed, key)``:
the same key (a query id) gives every method the same noise, so methods are compared with
common random numbers, and the same seed gives identical results.

Written by hand: the tick loop, its stopping rules and the event bookkeeping are the
experiment itself; no robotics library runs this world's controller.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from scenes.config import from_dict
from scenes.errors import ConfigError, DataFormatError
from scenes.io import read_json, stable_hash
from synthetic.config import SyntheticConfig
from synthetic.drive import Controller, RobotConfig, RobotState
from synthetic.generate import GT_DIR, FlightSimulator
from synthetic.guides import sample_field
from synthetic.truth import GroundTruth, read_ground_truth

MODES = ("open", "replan")
STATUSES = ("reached", "ended", "stuck", "timeout", "invalid")


@dataclass(frozen=True)
class LoopConfig:
    """How a path is executed (module docstring); SI units."""

    mode: str = "open"
    replan_every_s: float = 5.0
    goal_radius_m: float = 1.0
    timeout_factor: float = 3.0
    timeout_min_s: float = 20.0
    stuck_s: float = 6.0
    stuck_m: float = 0.3
    stop_speed_mps: float = 0.05
    stop_min_s: float = 1.0
    view_margin_m: float = 4.0
    contact_m: float = 0.1
    """Overlap of the body with an obstacle that counts as a collision."""
    safety: bool = True
    """The controller's safety layer; off, only the world's edge stops the UGV."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"{self.mode!r} is not one of {', '.join(MODES)}.", key="mode",
                              fix="mode: open (the path planned once) or replan")
        for key in ("replan_every_s", "goal_radius_m", "timeout_factor", "timeout_min_s", "stuck_s",
                    "stuck_m", "stop_speed_mps", "stop_min_s", "view_margin_m", "contact_m"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{v!r} must be a finite number > 0.", key=key)


@dataclass(frozen=True)
class View:
    """What a replanning method sees at time ``t``: a north-up crop of the world.

    Attributes:
        view_id: a name unique within the execution (``v<n>``).
        x0, y0: the crop's top-left pixel in world px (view px = world px - (x0, y0)).
        mask: (h, w) uint8 true class ids, the agents painted where they are at ``t``.
        rgb: (h, w, 3) float32 the world's colours with the agents (no camera effects).
        start_xy, target_xy: (2,) the UGV and the target in view px.
        heading: the UGV's heading (rad, x towards y).
        t: seconds since the flight's start.
        px_per_m: pixels per metre (the world's gsd).
    """

    view_id: str
    x0: int
    y0: int
    mask: NDArray[np.uint8]
    rgb: NDArray[np.float32]
    start_xy: NDArray[np.float64]
    target_xy: NDArray[np.float64]
    heading: float
    t: float
    px_per_m: float

    def to_world(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(xy, dtype=np.float64) + (self.x0, self.y0)


#: A method replanning on a view: (N, 2) route in view px, or None and the reason.
Replanner = Callable[[View], tuple[NDArray[np.float64] | None, str]]


class PointSampler:
    """Bilinear samples of one distance field at a few points, without scipy's per-call
    overhead (the controller samples one to five points a tick); ``map_coordinates(order=1,
    mode="nearest")``'s values to rounding. Other fields or many points go to
    :func:`~synthetic.guides.sample_field`."""

    def __init__(self, field_: NDArray[np.float32]) -> None:
        self.field = field_
        self.f = np.asarray(field_, dtype=np.float64)
        self.h, self.w = field_.shape

    def __call__(self, fld: NDArray[np.float32], xy: NDArray[np.float64]) -> NDArray[np.float64]:
        if fld is not self.field or len(xy) > 8:
            return sample_field(fld, xy)
        f, w1, h1 = self.f, self.w - 1, self.h - 1
        out = np.empty(len(xy))
        for n, (x, y) in enumerate(xy.tolist()):
            x = min(max(x, 0.0), float(w1))
            y = min(max(y, 0.0), float(h1))
            x0, y0 = int(x), int(y)
            x1, y1 = min(x0 + 1, w1), min(y0 + 1, h1)
            fx, fy = x - x0, y - y0
            out[n] = ((f[y0, x0] * (1 - fx) + f[y0, x1] * fx) * (1 - fy)
                      + (f[y1, x0] * (1 - fx) + f[y1, x1] * fx) * fy)
        return out


def synthetic_config_of(flight_root: str | Path) -> SyntheticConfig:
    """The :class:`SyntheticConfig` a synthetic flight was generated with (its ``scene.json``)."""
    path = Path(flight_root) / GT_DIR / "scene.json"
    scene = read_json(path, "synthetic scene")
    if not isinstance(scene, dict) or not isinstance(scene.get("config"), dict):
        raise DataFormatError("no 'config' object.", path=path,
                              fix="regenerate the flight with `udav sample`")
    return from_dict(SyntheticConfig, scene["config"], path=path)


class LoopWorld:
    """A synthetic flight's world, rebuilt to drive in again.

    The static world and the agents are regenerated from the flight's own config (the
    generator is deterministic by seed) and checked against ``ground_truth/world_mask.png``;
    the planning frames' true homographies and UGV poses come from ``ground_truth/``.

    Args:
        flight_root: a folder written by :func:`synthetic.generate_flight`.
        robot: the UGV's controller and dynamics; default the flight's own.
    """

    def __init__(self, flight_root: str | Path, robot: RobotConfig | None = None) -> None:
        from scenes.io import file_hash

        self.root = Path(flight_root)
        self.cfg = synthetic_config_of(self.root)
        self.signature = file_hash(self.root / GT_DIR / "scene.json")
        """The hash of the flight's scene.json (its config and what the generator drew)."""
        self.robot = robot or self.cfg.robot
        sim = FlightSimulator(None, self.cfg)
        path = self.root / GT_DIR / "world_mask.png"
        kept = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if kept is None or kept.shape != sim.mask_world.shape or not np.array_equal(kept, sim.mask_world):
            raise DataFormatError("the world rebuilt from scene.json differs from this mask: the flight "
                                  "was generated by another version of the toolkit.", path=path,
                                  fix="regenerate the flight with this version (`udav sample` or the run's data stage)")
        self.truth: GroundTruth = read_ground_truth(self.root)
        self.mask = sim.mask_world
        self.rgb = sim.rgb_world
        self.agents = sim.agents
        self.radii = np.array([a.radius_px for a in self.agents], dtype=np.float64)
        self.lethal_distance = sim.controller.dist
        self.sampler = PointSampler(self.lethal_distance)
        self.px_per_m = sim.px_per_m
        self.dt = 1.0 / (self.cfg.fps * self.robot.steps_per_frame)
        self.cruise_mps = min(self.cfg.ugv_speed_mps, self.robot.max_speed_mps)
        # the agents' motion, vectorised: p0 + u * amplitude * sin(2 pi t / period + phase)
        self._p0 = np.array([a.p0 for a in self.agents]).reshape(-1, 2)
        self._u = np.array([[math.cos(a.heading), math.sin(a.heading)] for a in self.agents]).reshape(-1, 2)
        self._amp = np.array([a.amplitude_px for a in self.agents])
        self._w = np.array([2 * math.pi / a.period_s for a in self.agents])
        self._phase = np.array([a.phase for a in self.agents])
        self._at: tuple[float, NDArray[np.float64]] | None = None

    @property
    def name(self) -> str:
        return self.cfg.flight_name

    def agents_at(self, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(M, 2) agent centres (world px) and (M,) radii at ``t`` s (the last one cached)."""
        if self._at is None or self._at[0] != t:
            s = np.sin(self._w * t + self._phase) * self._amp
            self._at = (t, self._p0 + self._u * s[:, None])
        return self._at[1], self.radii

    def start_of(self, frame_id: str) -> tuple[NDArray[np.float64], float, float]:
        """The UGV's true pose at a frame: world px, heading (rad), time (s)."""
        tr = self.truth
        if frame_id not in tr.ugv_world:
            raise DataFormatError(f"frame {frame_id!r} is not in the ground truth.", path=tr.root / "ugv_gt.csv")
        return tr.ugv_world[frame_id].copy(), math.radians(tr.ugv_heading_deg[frame_id]), tr.timestamp_s[frame_id]

    def frame_to_world(self, frame_id: str, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """Frame px -> world px through the frame's true homography."""
        from scenes.coords import apply_homography

        return apply_homography(self.truth.H_world_from_frame(frame_id), np.asarray(xy, dtype=np.float64))

    def inside(self, xy_world: NDArray[np.float64]) -> NDArray[np.bool_]:
        h, w = self.mask.shape
        xy = np.asarray(xy_world, dtype=np.float64).reshape(-1, 2)
        return (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)

    def view(self, xy: NDArray[np.float64], heading: float, target: NDArray[np.float64], t: float,
             view_id: str, margin_m: float) -> View:
        """The current view (module docstring): the box round the UGV and the target grown by
        ``margin_m``, inside the world; the agents painted at ``t``."""
        h, w = self.mask.shape
        m = margin_m * self.px_per_m
        lo = np.floor(np.minimum(xy, target) - m).astype(int)
        hi = np.ceil(np.maximum(xy, target) + m).astype(int) + 1
        x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        x1, y1 = min(int(hi[0]), w), min(int(hi[1]), h)
        mask = self.mask[y0:y1, x0:x1].copy()
        rgb = self.rgb[y0:y1, x0:x1].copy()
        for agent in self.agents:
            agent.paint(rgb, mask, (float(x0), float(y0)), t)
        return View(view_id, x0, y0, mask, rgb, np.asarray(xy, float) - (x0, y0),
                    np.asarray(target, float) - (x0, y0), heading, t, self.px_per_m)


@dataclass
class Execution:
    """One executed path: the outcome, the driven track and what happened on the way.

    Attributes:
        status: one of :data:`STATUSES`; ``reached`` is a success.
        reason: why it ended (always set).
        times: (N,) seconds since the flight's start, one per control tick (the first: t0).
        track: (N, 2) the UGV's centre, world px.
        overrides: (N,) what the safety layer overrode at each tick ("" none, "static", "agent", "outside").
        events: dicts ``{"t", "kind", ...}``: replan, replan_failed, intervention, collision, stop.
        metrics: :func:`loop_metrics`.
        routes: the routes driven, world px (the first is the method's own path).
    """

    status: str
    reason: str
    times: NDArray[np.float64]
    track: NDArray[np.float64]
    overrides: list[str]
    events: list[dict[str, Any]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    routes: list[NDArray[np.float64]] = field(default_factory=list)

    @property
    def success(self) -> bool:
        return self.status == "reached"


def invalid_execution(reason: str, start_world: NDArray[np.float64] | None = None) -> Execution:
    """A path that could not be executed (no path, off the frame or the world): a result."""
    track = np.zeros((0, 2)) if start_world is None else np.asarray(start_world, float).reshape(1, 2)
    ex = Execution("invalid", reason, np.zeros(len(track)), track, [""] * len(track))
    ex.metrics = {"success": False, "interventions": 0, "collisions": 0, "time_to_goal_s": None,
                  "stops": 0, "length_ratio": None, "min_clearance_m": None, "progress": 0.0,
                  "duration_s": 0.0, "replans": 0}
    return ex


class ClosedLoop:
    """One execution, tick by tick: ``ClosedLoop(world, ...).run()`` -> :class:`Execution`.

    Args:
        world: the world to drive in.
        start_world, heading, t0: the UGV's pose and the time at the planning frame.
        route_world: (N, 2) the method's path, world px.
        target_world: (2,) the query's target, world px.
        config: stopping rules, mode, safety.
        key: names the execution's noise (a query id: the same for every method).
        replan: the method on a view (``mode: replan``).
    """

    def __init__(self, world: LoopWorld, start_world: NDArray[np.float64], heading: float, t0: float,
                 route_world: NDArray[np.float64], target_world: NDArray[np.float64], config: LoopConfig,
                 *, key: str, replan: Replanner | None = None) -> None:
        if config.mode == "replan" and replan is None:
            raise ValueError("mode 'replan' needs a replan callable")
        self.world, self.cfg, self.replan = world, config, replan
        k = world.px_per_m
        seed = int(stable_hash("closed-loop", config.seed, key)[:12], 16)
        self.ctl = Controller(world.robot, k, world.cruise_mps, world.lethal_distance, world.agents_at,
                              np.random.default_rng(seed), safety=config.safety)
        self.ctl.sample = world.sampler
        self.ctl.set_route(route_world)
        self.state = RobotState(np.asarray(start_world, float).copy(), float(heading))
        self.t0 = self.t = float(t0)
        self.target = np.asarray(target_world, dtype=np.float64)
        self.d0 = float(np.hypot(*(self.target - self.state.xy)))
        self.timeout_s = max(config.timeout_min_s, config.timeout_factor * self.d0 / (world.cruise_mps * k))
        self.t_plan = self.t0
        self.times = [self.t0]
        self.track = [self.state.xy.copy()]
        self.overrides = [""]
        self.events: list[dict[str, Any]] = []
        self.routes = [np.asarray(route_world, dtype=np.float64)]
        self._n_view = 0
        self._window = max(1, int(round(config.stuck_s / world.dt)))
        self._driven = [0.0]  # cumulative driven length (px) after each tick

    def _replan_now(self) -> bool:
        """Plan again on the current view; True when a new route was set."""
        assert self.replan is not None
        self._n_view += 1
        v = self.world.view(self.state.xy, self.state.heading, self.target, self.t, f"v{self._n_view}",
                            self.cfg.view_margin_m)
        route, reason = self.replan(v)
        self.t_plan = self.t
        if route is None:
            self.events.append({"t": round(self.t, 3), "kind": "replan_failed", "reason": reason})
            return False
        rw = v.to_world(route)
        self.ctl.set_route(rw)
        self.routes.append(rw)
        self.events.append({"t": round(self.t, 3), "kind": "replan"})
        return True

    def _ended(self) -> tuple[str, str] | None:
        """The stopping rule met after the last tick, as (status, reason), or None."""
        cfg, k = self.cfg, self.world.px_per_m
        d = math.hypot(*(self.target - self.state.xy).tolist())
        if d <= cfg.goal_radius_m * k:
            return "reached", f"within {d / k:.2f} m of the target after {self.t - self.t0:.1f} s"
        if self.t - self.t0 >= self.timeout_s - 1e-9:
            return "timeout", f"{d / k:.1f} m from the target after the {self.timeout_s:.0f} s limit"
        if self.ctl.idle and not (self.cfg.mode == "replan" and self._replan_now()):
            return "ended", f"the route ended {d / k:.1f} m from the target"
        if len(self.track) > self._window:
            moved = (self._driven[-1] - self._driven[-self._window - 1]) / k
            if moved < cfg.stuck_m:
                return "stuck", (f"moved {moved:.2f} m in {cfg.stuck_s:g} s, {d / k:.1f} m from the target"
                                 + (f" (the safety layer blocked a step: {self.ctl.override})"
                                    if self.ctl.override else ""))
        return None

    def run(self) -> Execution:
        """Tick until a stopping rule holds; the execution with its metrics."""
        dt = self.world.dt
        while True:
            if (self.replan is not None and self.cfg.mode == "replan"
                    and self.t - self.t_plan >= self.cfg.replan_every_s - 1e-9):
                self._replan_now()
            prev = self.state.xy
            self.state = self.ctl.step(self.state, self.t, dt)
            self.t += dt
            self.times.append(self.t)
            self.track.append(self.state.xy.copy())
            self._driven.append(self._driven[-1] + math.hypot(*(self.state.xy - prev).tolist()))
            self.overrides.append(self.ctl.override or "")
            end = self._ended()
            if end is not None:
                break
        ex = Execution(end[0], end[1], np.asarray(self.times), np.asarray(self.track), self.overrides,
                       self.events, routes=self.routes)
        ex.metrics = loop_metrics(ex, self.world, self.target, self.cfg)
        ex.events = sorted(ex.events + ex.metrics.pop("_events"), key=lambda e: e["t"])
        return ex


def _episodes(flags: NDArray[np.bool_], times: NDArray[np.float64], merge_s: float = 0.0
              ) -> list[tuple[int, int]]:
    """(first, last) tick index of each run of True, runs less than ``merge_s`` apart merged."""
    idx = np.flatnonzero(flags)
    if not len(idx):
        return []
    out = [[int(idx[0]), int(idx[0])]]
    for i in idx[1:]:
        if times[i] - times[out[-1][1]] <= max(merge_s, 0.0) + 1e-9 and (merge_s > 0 or i == out[-1][1] + 1):
            out[-1][1] = int(i)
        else:
            out.append([int(i), int(i)])
    return [(a, b) for a, b in out]


def loop_metrics(ex: Execution, world: LoopWorld, target: NDArray[np.float64], cfg: LoopConfig) -> dict[str, Any]:
    """The closed-loop metrics of an execution (module docstring); ``_events`` holds the
    intervention, collision and stop events found on the way."""
    k, times, track = world.px_per_m, ex.times, ex.track
    body = world.robot.body_radius_m * k
    d_static = sample_field(world.lethal_distance, track)
    d_agent = np.full(len(track), np.inf)
    for i, (t, xy) in enumerate(zip(times, track, strict=True)):
        c, r = world.agents_at(float(t))
        if len(c):
            d_agent[i] = float(np.min(np.hypot(*(c - xy).T) - r))
    gap = np.minimum(d_static, d_agent) - body
    events: list[dict[str, Any]] = []
    interventions = _episodes(np.array([o == "static" for o in ex.overrides]), times, merge_s=1.0)
    step = np.concatenate([[0.0], np.hypot(*np.diff(track, axis=0).T)])
    moving = step > 0  # a person walking into a standing UGV is not the path's collision
    hit_static = moving & (d_static - body < -cfg.contact_m * k)
    hit_agent = moving & (d_agent - body < -cfg.contact_m * k)
    collisions = _episodes(hit_static | hit_agent, times, merge_s=1.0)
    speed = step / max(world.dt, 1e-9) / k
    still = speed < cfg.stop_speed_mps
    still[0] = False
    stops = [(a, b) for a, b in _episodes(still, times)
             if times[b] - times[a] + world.dt >= cfg.stop_min_s - 1e-9 and b < len(track) - 1]
    for kind, eps in (("intervention", interventions), ("collision", collisions), ("stop", stops)):
        events += [{"t": round(float(times[a]), 3), "kind": kind, "duration_s": round(float(times[b] - times[a]
                                                                                             + world.dt), 3)}
                   for a, b in eps]
    straight = float(np.hypot(*(target - track[0])))
    to_circle = straight - cfg.goal_radius_m * k
    d_end = float(np.hypot(*(target - track[-1])))
    driven = float(step.sum())
    return {
        "success": ex.status == "reached",
        "interventions": len(interventions),
        "collisions": len(collisions),
        "collisions_static": len(_episodes(hit_static, times, merge_s=1.0)),
        "collisions_agent": len(_episodes(hit_agent, times, merge_s=1.0)),
        "time_to_goal_s": round(float(times[-1] - times[0]), 3) if ex.status == "reached" else None,
        "stops": len(stops),
        "length_ratio": round(driven / to_circle, 4) if to_circle > 0 else None,
        "min_clearance_m": round(float(gap.min()) / k, 4) if np.isfinite(gap.min()) else None,
        "progress": round(1.0 - d_end / straight, 4) if straight > 0 else 1.0,
        "duration_s": round(float(times[-1] - times[0]), 3),
        "driven_m": round(driven / k, 3),
        "replans": sum(1 for e in ex.events if e["kind"] == "replan"),
        "_events": events,
    }


def execute_path(world: LoopWorld, frame_id: str, frame_size: tuple[int, int],
                 waypoints: NDArray[np.float64] | None, target_xy: NDArray[np.float64], config: LoopConfig,
                 *, key: str, replan: Replanner | None = None, no_path_reason: str = "no path") -> Execution:
    """Execute a path drawn on frame ``frame_id`` ((W, H) ``frame_size``) towards ``target_xy``
    (frame px), from the UGV's true pose at that frame. A path that is None, leaves the frame
    or maps off the world is ``invalid`` with the reason."""
    start, heading, t0 = world.start_of(frame_id)
    if waypoints is None:
        return invalid_execution(no_path_reason, start)
    wp = np.asarray(waypoints, dtype=np.float64)
    w, h = frame_size
    out = np.flatnonzero((wp[:, 0] < -0.5) | (wp[:, 0] > w - 0.5) | (wp[:, 1] < -0.5) | (wp[:, 1] > h - 0.5))
    if len(out):
        x, y = wp[out[0]]
        return invalid_execution(f"the path leaves the frame: waypoint {int(out[0])} at ({x:.1f}, {y:.1f}) "
                                 f"is outside {frame_id} ({w}x{h})", start)
    route = world.frame_to_world(frame_id, wp)
    target = world.frame_to_world(frame_id, np.asarray(target_xy, dtype=np.float64)[None])[0]
    if not world.inside(route).all() or not world.inside(target[None]).all():
        return invalid_execution("the path maps outside the simulated world", start)
    # the route starts at the UGV: its first waypoint is where the method put the start
    return ClosedLoop(world, start, heading, t0, route, target, config, key=key, replan=replan).run()


def with_robot(world: LoopWorld, **changes: Any) -> LoopWorld:
    """A copy of ``world`` whose UGV has other controller or dynamics settings."""
    new = object.__new__(LoopWorld)
    new.__dict__.update(world.__dict__)
    new.robot = replace(world.robot, **changes)
    new.dt = 1.0 / (new.cfg.fps * new.robot.steps_per_frame)
    new.cruise_mps = min(new.cfg.ugv_speed_mps, new.robot.max_speed_mps)
    new._at = None
    return new
