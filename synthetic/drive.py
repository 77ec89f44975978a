"""A UGV that drives itself: a unicycle following the operator's PathGuide with pure pursuit.

The operator's latest PathGuide 1 (world px) is the route. Each control step (``dt``):

1. **pure pursuit**: the goal point lies ``lookahead_m`` along the route past the point
   closest to the robot (progress never runs backwards); curvature ``2 sin(alpha) / L``;
   a goal behind the robot (``|alpha|`` > 100 degrees) is turned to on the spot;
2. **speed**: cruise speed, braking as ``sqrt(2 a d)`` to the route's end (with an
   optimistic deceleration, so the robot sometimes overshoots a little) and slowing in
   sharp turns; stopped within ``goal_tolerance_m`` of the end or once level with it;
3. **reactive avoidance** of the moving agents: one ahead within ``avoid_radius_m`` and
   in the robot's way slows it (to a stop at ``body_radius`` + its size) and steers it
   away; one that stays in the way for 3 s is gone round like a rock;
4. **actuation lag** (first order, ``lag_s``) and the limits ``max_speed_mps``,
   ``max_accel_mps2``, ``max_turn_rate_dps``;
5. **slip**: the speed realised differs by a relative ``slip`` (Gaussian) and the
   heading random-walks by ``heading_noise_dps`` per square-root second;
6. **safety**: a step that would bring the robot's centre within ``body_radius_m`` of a
   lethal cell (the static obstacles) or of a moving agent is not taken: the robot
   steers along the obstacle within its turn budget, or stops; blocked by a static
   obstacle it turns on the spot to the obstacle's tangent and creeps round it. So the
   robot never enters a lethal cell.

Written by hand: the few lines of a kinematic unicycle and pure pursuit do not justify a
robotics dependency, and every step must draw from the flight's seeded generator.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from scenes.errors import ConfigError
from synthetic.guides import sample_field


@dataclass(frozen=True)
class RobotConfig:
    """The UGV's controller and dynamics (SI units; the cruise speed is the flight's
    ``ugv_speed_mps``)."""

    max_speed_mps: float = 1.6
    max_accel_mps2: float = 0.8
    max_turn_rate_dps: float = 60.0
    lookahead_m: float = 2.5
    lag_s: float = 0.35
    slip: float = 0.06
    heading_noise_dps: float = 4.0
    goal_tolerance_m: float = 0.3
    brake_optimism: float = 1.3
    body_radius_m: float = 0.4
    avoid_radius_m: float = 3.0
    steps_per_frame: int = 10

    def __post_init__(self) -> None:
        for key in ("max_speed_mps", "max_accel_mps2", "max_turn_rate_dps", "lookahead_m", "lag_s",
                    "goal_tolerance_m", "brake_optimism", "body_radius_m", "avoid_radius_m"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{v!r} must be a finite number > 0.", key=key)
        for key in ("slip", "heading_noise_dps"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{v!r} must be a finite number >= 0.", key=key)
        if self.steps_per_frame < 1:
            raise ConfigError(f"{self.steps_per_frame} must be >= 1.", key="steps_per_frame")


@dataclass
class RobotState:
    """Pose (world px, radians x towards y) and the realised speed (px/s) and turn rate (rad/s)."""

    xy: NDArray[np.float64]
    heading: float
    v: float = 0.0
    omega: float = 0.0


#: Moving obstacles at time t: (M, 2) centres (world px) and (M,) radii (px).
AgentsAt = Callable[[float], tuple[NDArray[np.float64], NDArray[np.float64]]]


class Controller:
    """Pure pursuit along a route with the dynamics and safety of the module docstring.

    Args:
        config: the controller and dynamics.
        px_per_m: world pixels per metre.
        cruise_mps: the speed the robot drives at when nothing slows it.
        lethal_distance: (H, W) float32 distance (world px) from each cell to the nearest
            lethal cell (0 inside one).
        agents: moving obstacles at a time.
        rng: the robot's own generator (slip and heading noise).
    """

    def __init__(self, config: RobotConfig, px_per_m: float, cruise_mps: float,
                 lethal_distance: NDArray[np.float32], agents: AgentsAt, rng: np.random.Generator,
                 *, safety: bool = True) -> None:
        self.cfg = config
        self.safety = safety
        self.sample: Callable[[NDArray[np.float32], NDArray[np.float64]], NDArray[np.float64]] = sample_field
        """The distance field's sampler (bilinear); the closed loop swaps in a faster one."""
        self.k = px_per_m
        self.cruise = min(cruise_mps, config.max_speed_mps) * px_per_m
        self.dist = lethal_distance
        self.agents = agents
        self.rng = rng
        self.route: NDArray[np.float64] | None = None
        self._s: NDArray[np.float64] = np.zeros(0)
        self._progress = 0
        self._streak = 0
        self._wait_s = 0.0
        self._side: float | None = None
        self._agent_block: int | None = None
        self.arrived = False
        self.blocked_steps = 0
        self.override: str | None = None
        """What the safety layer overrode in the last :meth:`step`: None (the commanded step was
        taken), ``"static"`` (it led too close to a lethal cell), ``"agent"`` or ``"outside"``."""

    @property
    def idle(self) -> bool:
        """No route yet, or the end of the last one reached: the robot waits for a command."""
        return self.route is None or self.arrived

    def set_route(self, route_world: Sequence[Sequence[float]] | NDArray[np.float64]) -> None:
        """Follow a new route (the operator's latest PathGuide, world px), densified to ~1 px."""
        r = np.asarray(route_world, dtype=np.float64)
        seg = np.hypot(*np.diff(r, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        n = max(int(s[-1]) + 2, 2)
        dense = np.linspace(0.0, s[-1], n)
        self.route = np.column_stack([np.interp(dense, s, r[:, 0]), np.interp(dense, s, r[:, 1])])
        self._s = dense
        self._progress = 0
        self.arrived = False

    def safe(self, xy: NDArray[np.float64], t: float, frm: NDArray[np.float64] | None = None) -> bool:
        """The robot's centre at ``xy`` keeps ``body_radius`` from lethal cells and agents; a
        robot already closer than that (coming ``frm``) may move away or squeeze along (see
        below), and never into a lethal cell. With ``safety=False`` only the world's edge
        stops it (closed-loop experiments without the safety layer)."""
        return self.blocker(xy, t, frm) is None

    def blocker(self, xy: NDArray[np.float64], t: float, frm: NDArray[np.float64] | None = None) -> str | None:
        """Why a step to ``xy`` is unsafe (:meth:`safe`): ``"outside"`` the world, ``"static"``
        (a lethal cell), ``"agent"``; None when it is safe."""
        h, w = self.dist.shape
        if not (0 <= xy[0] <= w - 1 and 0 <= xy[1] <= h - 1):
            return "outside"
        if not self.safety:
            return None
        body = self.cfg.body_radius_m * self.k
        d_new = float(self.sample(self.dist, xy[None])[0])
        if d_new < body - 0.5:  # half a pixel of slack: sliding along an edge is not blocked
            # closer than its radius, the robot may move away, or squeeze along a gap (losing at
            # most 0.1 px a step, never nearer than half its radius); never into a lethal cell
            d_old = float(self.sample(self.dist, frm[None])[0]) if frm is not None else 0.0
            if d_new < 0.5 * body or d_new < d_old - 0.1:
                return "static"
        centres, radii = self.agents(t)
        if len(centres):
            d = np.hypot(*(centres - xy).T)
            close = d < radii + body
            if np.any(close):
                if frm is None:
                    return "agent"
                d_old_a = np.hypot(*(centres - frm).T)
                if np.any(close & (d <= d_old_a)):
                    return "agent"
        return None

    def _round(self, st: RobotState, obstacle: NDArray[np.float64] | None, goal: NDArray[np.float64],
               w_max: float) -> tuple[float, float]:
        """Blocked: turn on the spot to the obstacle's tangent on the side of the goal (leaning
        slightly away from it), then creep along it. The obstacle is the static field's nearest
        (``obstacle`` None) or an agent standing at ``obstacle``."""
        if obstacle is None:
            gy, gx = self._grad(st.xy)
            g = np.array([gx, gy])
        else:
            g = st.xy - obstacle
        g = g / (np.linalg.norm(g) + 1e-9)
        tangent = np.array([-g[1], g[0]])
        if self._side is None:  # chosen once per obstacle: no dithering with the goal straight behind it
            self._side = 1.0 if tangent @ (goal - st.xy) >= 0 else -1.0
        tangent = tangent * self._side
        want = tangent + 0.4 * g
        alpha = (math.atan2(want[1], want[0]) - st.heading + math.pi) % (2 * math.pi) - math.pi
        if abs(alpha) > math.radians(10):
            return 0.0, math.copysign(w_max, alpha)
        return 0.4 * self.cruise, alpha / max(self.cfg.lag_s, 0.1)

    def _escape(self, st: RobotState, goal: NDArray[np.float64], w_max: float) -> tuple[float, float]:
        """Blocked by static obstacles: the way out is the direction whose probe 0.6 m away has the
        most clearance (up to what the robot needs), ties going towards the goal -- round a rock,
        or back out of a gap too narrow to pass. Turn to it on the spot, then creep."""
        k, body = self.k, self.cfg.body_radius_m * self.k
        ang = np.linspace(-math.pi, math.pi, 24, endpoint=False)
        probes = st.xy + 0.6 * k * np.column_stack([np.cos(ang), np.sin(ang)])
        room = np.minimum(self.sample(self.dist, probes), body + 0.5 * k)
        to_goal = math.atan2(goal[1] - st.xy[1], goal[0] - st.xy[0])
        best = float(ang[int(np.argmax(room + 2.0 * np.cos(ang - to_goal)))])
        alpha = (best - st.heading + math.pi) % (2 * math.pi) - math.pi
        if abs(alpha) > math.radians(10):
            return 0.0, math.copysign(w_max, alpha)
        return 0.4 * self.cruise, alpha / max(self.cfg.lag_s, 0.1)

    def _grad(self, xy: NDArray[np.float64]) -> tuple[float, float]:
        """(d/dy, d/dx) of the obstacle distance field at ``xy`` (central differences, 1 px)."""
        e = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        d = self.sample(self.dist, xy[None] + e)
        return 0.5 * float(d[2] - d[3]), 0.5 * float(d[0] - d[1])

    def _commands(self, st: RobotState, t: float) -> tuple[float, float]:
        cfg, k = self.cfg, self.k
        if self.route is None:
            return 0.0, 0.0
        lo = max(self._progress - 2, 0)
        hi = min(self._progress + int(4 * cfg.lookahead_m * k) + 4, len(self.route))
        closest = lo + int(np.argmin(np.hypot(*(self.route[lo:hi] - st.xy).T)))
        self._progress = max(self._progress, closest)
        d_goal = float(np.hypot(*(self.route[-1] - st.xy)))
        if d_goal <= cfg.goal_tolerance_m * k or self._s[self._progress] >= self._s[-1] - cfg.goal_tolerance_m * k:
            self.arrived = True
            return 0.0, 0.0  # arrived, or level with the end having passed it (an overshoot)
        s_goal = self._s[self._progress] + cfg.lookahead_m * k
        j = min(int(np.searchsorted(self._s, s_goal)), len(self.route) - 1)
        goal = self.route[j]
        ang = math.atan2(goal[1] - st.xy[1], goal[0] - st.xy[0])
        alpha = (ang - st.heading + math.pi) % (2 * math.pi) - math.pi
        w_max = math.radians(cfg.max_turn_rate_dps)
        if abs(alpha) > math.radians(100):
            return 0.0, math.copysign(w_max, alpha)
        body = cfg.body_radius_m * k
        near = float(self.sample(self.dist, st.xy[None])[0])
        if self._streak >= 2 and near < body + 0.3 * k:
            return self._escape(st, goal, w_max)
        if near >= body + 0.3 * k and self._wait_s <= 3.0:
            self._side = None
        kappa = 2.0 * math.sin(alpha) / (cfg.lookahead_m * k)
        brake = math.sqrt(2.0 * cfg.brake_optimism * cfg.max_accel_mps2 * k * d_goal)
        v = min(self.cruise, brake) / (1.0 + 0.5 * abs(kappa) * cfg.lookahead_m * k)
        omega = v * kappa
        if near < body + 0.6 * k:  # a static obstacle close by: turn away from it, slow down
            gy, gx = self._grad(st.xy)
            fwd = np.array([math.cos(st.heading), math.sin(st.heading)])
            toward = -np.array([gx, gy])
            if toward @ fwd > 0:
                side = fwd[0] * toward[1] - fwd[1] * toward[0]
                closeness = 1.0 - (near - body) / (0.6 * k)
                omega -= math.copysign(0.8 * w_max * min(max(closeness, 0.0), 1.0), side)
                v *= 0.5 + 0.5 * min(max(1.0 - closeness, 0.0), 1.0)
        self._agent_block = None
        centres, radii = self.agents(t)
        if len(centres):
            rel = centres - st.xy
            d = np.hypot(*rel.T)
            fwd = np.array([math.cos(st.heading), math.sin(st.heading)])
            along = rel @ fwd
            across = fwd[0] * rel[:, 1] - fwd[1] * rel[:, 0]  # > 0: agent to the right (y down)
            for i in np.flatnonzero((d < cfg.avoid_radius_m * k) & (along > 0)):
                stop = radii[i] + body + 0.3 * k
                if abs(across[i]) > stop + 0.5 * k:
                    continue  # it stands or walks beside the robot's way
                if self._wait_s > 3.0:  # it does not move off: go round it like a rock
                    return self._round(st, centres[i], goal, w_max)
                if abs(across[i]) < stop:
                    v *= min(max(float((along[i] - stop) / (cfg.avoid_radius_m * k - stop)), 0.0), 1.0)
                    self._agent_block = int(i)
                omega -= math.copysign(0.6 * w_max * (1.0 - d[i] / (cfg.avoid_radius_m * k)), across[i])
        return v, min(max(float(omega), -w_max), w_max)

    def step(self, st: RobotState, t: float, dt: float) -> RobotState:
        """Advance ``st`` by ``dt`` seconds at time ``t`` (module docstring)."""
        cfg, k = self.cfg, self.k
        v_cmd, w_cmd = self._commands(st, t)
        self._wait_s = self._wait_s + dt if (self._agent_block is not None and v_cmd < 0.05 * k) else 0.0
        blend = min(1.0, dt / cfg.lag_s)
        v_des = st.v + (v_cmd - st.v) * blend
        a = cfg.max_accel_mps2 * k * dt
        v = min(max(float(v_des), max(st.v - a, 0.0)), min(st.v + a, cfg.max_speed_mps * k))
        w_max = math.radians(cfg.max_turn_rate_dps)
        omega = min(max(float(st.omega + (w_cmd - st.omega) * blend), -w_max), w_max)
        heading = st.heading + omega * dt + self.rng.normal(0.0, math.radians(cfg.heading_noise_dps)
                                                            * math.sqrt(dt))
        v_real = min(max(float(v * (1.0 + self.rng.normal(0.0, cfg.slip))), 0.0), cfg.max_speed_mps * k)
        self.override = None
        if v_real <= 0:
            return RobotState(st.xy.copy(), heading, v, omega)
        # an unsafe step is steered along the obstacle, within what is left of this step's
        # turn-rate budget (the robot slides round a rock's edge); with no safe heading it stops
        lo, hi = -w_max * dt - omega * dt, w_max * dt - omega * dt
        for dh in (0.0, 0.5 * hi, hi, 0.5 * lo, lo):
            h2 = heading + dh
            nxt = st.xy + v_real * dt * np.array([math.cos(h2), math.sin(h2)])
            why = self.blocker(nxt, t + dt, st.xy)
            if why is None:
                self._streak = 0
                return RobotState(nxt, h2, v, omega + dh / dt)
            if dh == 0.0:
                self.override = why
        self.blocked_steps += 1
        self._streak += 1
        return RobotState(st.xy.copy(), heading, 0.0, omega)
