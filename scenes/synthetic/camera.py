"""The trail, the UGV's motion along it and the UAV camera's homographies.

World coordinates are the pixels of the world mosaic (x right, y down, ``gsd_m``
metres per pixel). ``H_world_from_frame[i]`` maps frame ``i`` pixels (x, y, 1) to
world pixels; its inverse ``H_frame_from_world[i]`` is what renders the frame
(``cv2.warpPerspective(world, H_frame_from_world, (W, H))``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from scenes.synthetic.config import SyntheticConfig


@dataclass(frozen=True)
class Trail:
    """A smooth dirt trail: dense centreline ``xy`` (N, 2) world px with arc length ``s`` (N,)."""

    xy: NDArray[np.float64]
    s: NDArray[np.float64]
    half_width_px: float

    def at(self, s: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """(..., 2) centreline points at arc length(s) ``s`` (px), linear between samples."""
        s = np.asarray(s, dtype=np.float64)
        return np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], -1)

    def tangent_angle(self, s: NDArray[np.float64] | float, ds: float = 4.0) -> NDArray[np.float64]:
        """Direction of travel (radians, x towards y) at arc length ``s``."""
        d = self.at(np.asarray(s) + ds) - self.at(np.asarray(s) - ds)
        return np.arctan2(d[..., 1], d[..., 0])

    def shifted(self, offset: NDArray[np.float64]) -> Trail:
        return Trail(self.xy + offset, self.s, self.half_width_px)


def make_trail(cfg: SyntheticConfig, length_px: float, rng: np.random.Generator) -> Trail:
    """A meandering centreline along +x, resampled every world pixel."""
    x = np.linspace(0.0, length_px, int(length_px) + 1)
    y = np.zeros_like(x)
    amp_base = 0.18 * cfg.height
    for _ in range(3):
        wavelength = rng.uniform(0.8, 2.2) * cfg.width
        amp = amp_base * rng.uniform(0.3, 1.0)
        y += amp * np.sin(2 * np.pi * x / wavelength + rng.uniform(0, 2 * np.pi))
        amp_base *= 0.5
    xy = np.column_stack([x, y])
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    dense = np.arange(0.0, s[-1], 1.0)
    xy = np.column_stack([np.interp(dense, s, xy[:, 0]), np.interp(dense, s, xy[:, 1])])
    return Trail(xy, dense, cfg.px(cfg.trail_width_m) / 2)


@dataclass(frozen=True)
class Motion:
    """Timestamps, the UGV's arc length along the trail and its lateral offset per time."""

    times_s: NDArray[np.float64]
    s0_px: float
    speed_px_s: float
    lateral_amp_px: float
    lateral_period_s: float
    lateral_phase: float

    def ugv_s(self, t: NDArray[np.float64] | float) -> NDArray[np.float64]:
        return self.s0_px + self.speed_px_s * np.asarray(t, dtype=np.float64)

    def ugv_pose(self, trail: Trail, t: NDArray[np.float64] | float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """((..., 2) world xy, (...) heading radians) of the UGV's centre at time(s) ``t`` (s)."""
        s = self.ugv_s(t)
        ang = trail.tangent_angle(s)
        off = self.lateral_amp_px * np.sin(2 * np.pi * np.asarray(t) / self.lateral_period_s
                                           + self.lateral_phase)
        normal = np.stack([-np.sin(ang), np.cos(ang)], -1)
        return trail.at(s) + normal * np.asarray(off)[..., None], ang


def frame_corners(width: int, height: int) -> NDArray[np.float64]:
    """(4, 2) pixel coordinates of the frame's corner pixel centres (TL, TR, BR, BL)."""
    return np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)


def camera_homographies(cfg: SyntheticConfig, trail: Trail, motion: Motion,
                        rng: np.random.Generator) -> NDArray[np.float64]:
    """(T, 3, 3) ``H_world_from_frame`` of a UAV flying ahead of the UGV along the trail.

    Per frame: centre = trail point ``camera_lead * width`` ahead of the UGV plus a
    smooth sideways drift; yaw = half the local trail direction plus a smooth wobble;
    scale (world px per frame px) varies smoothly around 1; the four footprint
    corners jitter smoothly by ``perspective * size`` (the perspective change).
    """
    t = motion.times_s
    n = len(t)
    w, h = cfg.width, cfg.height
    lead = cfg.camera_lead * w
    s_cam = motion.ugv_s(t) + lead
    centre = trail.at(s_cam)
    ang_trail = trail.tangent_angle(s_cam, ds=0.3 * w)

    def wobble(amp: float, period_frames: tuple[float, float]) -> NDArray[np.float64]:
        per = rng.uniform(*period_frames)
        per2 = rng.uniform(*period_frames) * 0.6
        ph, ph2 = rng.uniform(0, 2 * np.pi, 2)
        i = np.arange(n)
        return amp * (0.7 * np.sin(2 * np.pi * i / per + ph) + 0.3 * np.sin(2 * np.pi * i / per2 + ph2))

    yaw = 0.5 * ang_trail + np.deg2rad(wobble(cfg.yaw_jitter_deg, (30, 60)))
    scale = 1.0 + wobble(cfg.scale_jitter, (25, 50))
    side = wobble(0.04 * h, (20, 45))
    normal = np.stack([-np.sin(ang_trail), np.cos(ang_trail)], -1)
    centre = centre + normal * side[:, None]
    corners = frame_corners(w, h)
    local = corners - [(w - 1) / 2, (h - 1) / 2]
    jitter = np.stack([np.stack([wobble(cfg.perspective * w, (15, 40)),
                                 wobble(cfg.perspective * h, (15, 40))], -1) for _ in range(4)], 1)
    out = np.empty((n, 3, 3), dtype=np.float64)
    for i in range(n):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        rot = np.array([[c, -s], [s, c]])
        world = (local * scale[i]) @ rot.T + centre[i] + jitter[i]
        H = cv2.getPerspectiveTransform(corners.astype(np.float32), world.astype(np.float32))
        out[i] = H / H[2, 2]
    return out


def translate(H: NDArray[np.float64], offset: NDArray[np.float64]) -> NDArray[np.float64]:
    """Left-multiply (..., 3, 3) homographies by a translation of ``offset`` (2,) world px."""
    T = np.eye(3)
    T[:2, 2] = offset
    return T @ H
