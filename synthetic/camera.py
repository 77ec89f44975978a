"""The trail and the UAV camera's homographies.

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

from synthetic.config import SyntheticConfig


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

    def project(self, xy: NDArray[np.float64], s_hint: float, window_px: float = 200.0) -> float:
        """Arc length of the centreline point nearest ``xy`` within ``window_px`` of ``s_hint``."""
        lo = int(np.searchsorted(self.s, s_hint - window_px))
        hi = max(int(np.searchsorted(self.s, s_hint + window_px)), lo + 1)
        seg = self.xy[lo:hi]
        return float(self.s[lo + int(np.argmin(np.hypot(*(seg - xy).T)))])


def make_trail(cfg: SyntheticConfig, length_px: float, rng: np.random.Generator) -> Trail:
    """A meandering centreline along +x, resampled every world pixel."""
    x = np.linspace(0.0, length_px, int(length_px) + 1)
    y = np.zeros_like(x)
    amp_base = cfg.px(cfg.trail_meander_m)
    for _ in range(3):
        wavelength = cfg.px(rng.uniform(*cfg.trail_wavelength_m))
        amp = amp_base * rng.uniform(0.3, 1.0)
        y += amp * np.sin(2 * np.pi * x / wavelength + rng.uniform(0, 2 * np.pi))
        amp_base *= 0.5
    xy = np.column_stack([x, y])
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    dense = np.arange(0.0, s[-1], 1.0)
    xy = np.column_stack([np.interp(dense, s, xy[:, 0]), np.interp(dense, s, xy[:, 1])])
    return Trail(xy, dense, cfg.px(cfg.trail_width_m) / 2)


def frame_corners(width: int, height: int) -> NDArray[np.float64]:
    """(4, 2) pixel coordinates of the frame's corner pixel centres (TL, TR, BR, BL)."""
    return np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)


class CameraRig:
    """The UAV camera flying ahead of the UGV along the trail.

    Frame ``i``'s centre is the trail point ``camera_lead * width`` ahead of ``s_cam`` (the
    arc length the camera operator tracks: a causal smoothing of the UGV's progress, so
    the camera follows the robot that really drives), plus a smooth sideways drift; yaw
    is half the local trail direction plus a smooth wobble; scale (world px per frame px)
    varies smoothly around 1; the four footprint corners jitter smoothly by
    ``perspective * size`` (the perspective change). The wobbles are drawn once, up front,
    from ``rng``: the camera at frame ``i`` depends on nothing later than frame ``i``.
    """

    def __init__(self, cfg: SyntheticConfig, trail: Trail, n: int, rng: np.random.Generator) -> None:
        self.cfg, self.trail = cfg, trail
        w, h = cfg.width, cfg.height

        def wobble(amp: float, period_frames: tuple[float, float]) -> NDArray[np.float64]:
            per = rng.uniform(*period_frames)
            per2 = rng.uniform(*period_frames) * 0.6
            ph, ph2 = rng.uniform(0, 2 * np.pi, 2)
            i = np.arange(n)
            return amp * (0.7 * np.sin(2 * np.pi * i / per + ph) + 0.3 * np.sin(2 * np.pi * i / per2 + ph2))

        self.yaw = np.deg2rad(wobble(cfg.yaw_jitter_deg, (30, 60)))
        self.scale = 1.0 + wobble(cfg.scale_jitter, (25, 50))
        self.side = wobble(0.04 * h, (20, 45))
        self.jitter = np.stack([np.stack([wobble(cfg.perspective * w, (15, 40)),
                                          wobble(cfg.perspective * h, (15, 40))], -1) for _ in range(4)], 1)
        self.lead = cfg.camera_lead * w

    def reach_px(self) -> float:
        """How far from its centre (world px) a frame's footprint can reach."""
        cfg = self.cfg
        half = 0.5 * float(np.hypot(cfg.width, cfg.height))
        return half * float(self.scale.max()) + float(np.abs(self.jitter).max()) + float(np.abs(self.side).max())

    def H_world_from_frame(self, i: int, s_cam: float) -> NDArray[np.float64]:
        """(3, 3) ``H_world_from_frame`` of frame ``i`` with the camera tracking arc length ``s_cam``."""
        w, h = self.cfg.width, self.cfg.height
        s = s_cam + self.lead
        ang = float(self.trail.tangent_angle(s, ds=0.3 * w))
        centre = self.trail.at(s) + np.array([-np.sin(ang), np.cos(ang)]) * self.side[i]
        yaw = 0.5 * ang + self.yaw[i]
        corners = frame_corners(w, h)
        local = corners - [(w - 1) / 2, (h - 1) / 2]
        c, sn = np.cos(yaw), np.sin(yaw)
        world = (local * self.scale[i]) @ np.array([[c, -sn], [sn, c]]).T + centre + self.jitter[i]
        H = cv2.getPerspectiveTransform(corners.astype(np.float32), world.astype(np.float32))
        return np.asarray(H / H[2, 2], dtype=np.float64)
