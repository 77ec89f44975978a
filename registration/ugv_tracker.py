"""A UGV localiser that is right or says it is lost (``udav tracks --ugv track``).

Each frame is warped, through the chained registration ``H_seed_from_cur``, onto a
small *ground-stabilised canvas*: a similarity of the seed frame's pixels centred on
the vehicle and scaled so that the vehicle spans about ``canvas_target_px``. On the
canvas the camera's translation, rotation, zoom and tilt are gone and the vehicle keeps
its seed size, so what is left is the vehicle's own motion. Three sources propose where
it is:

* an established appearance tracker (OpenCV CSRT, KCF or MIL) running on the canvas;
* motion-compensated change detection: the per-pixel median of earlier frames warped
  onto the canvas (``background_lags``) is a background without the vehicle, and the
  blobs of the difference near the predicted position are moving objects;
* normalised cross-correlation with a bank of verified vehicle templates (the seed's
  template is always kept) in a gate around the prediction.

Every candidate is *verified* before it is reported ``ok``: its patch must match the
template bank (NCC, invariant to the gain and offset of a shadow) and, while the
vehicle is moving, show foreground in the stabilised difference. A tracker that slides
onto the ground loses both, so the frame turns ``lost`` with the reason; the position
then coasts on the constant-velocity prediction (in ground coordinates) and the gate
widens until a candidate verifies again, when the tracker is re-initialised there
(re-acquisition). A cut registration chain ends the track (``missing``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from registration.geometry import compose, invert
from registration.localise import UgvObservation, UgvStatus, missing
from registration.ugv_physics import MotionGate, UgvPhysics
from scenes.coords import apply_homography, inside_image
from scenes.errors import ConfigError, DataFormatError

SOURCE = "track"
Appearance = Literal["auto", "csrt", "kcf", "mil"]
LeaveOut = Literal["no", "verdicts", "everywhere"]
BoxXYWH = tuple[float, float, float, float]


class AppearanceTracker(Protocol):
    """What the localiser needs of an appearance tracker (OpenCV's Tracker API)."""

    def init(self, image: NDArray[np.uint8], box: tuple[int, int, int, int]) -> Any: ...

    def update(self, image: NDArray[np.uint8]) -> tuple[bool, Any]: ...


TrackerFactory = Callable[[], AppearanceTracker]


def available_appearance() -> list[str]:
    """The appearance trackers this OpenCV build offers (CSRT and KCF need opencv-contrib)."""
    names = {"csrt": "TrackerCSRT_create", "kcf": "TrackerKCF_create", "mil": "TrackerMIL_create"}
    return [k for k, fn in names.items() if hasattr(cv2, fn)]


def opencv_tracker(name: str) -> TrackerFactory:
    """A factory of OpenCV trackers by name (``auto``: CSRT when available, else MIL)."""
    have = available_appearance()
    if name == "auto":
        name = "csrt" if "csrt" in have else "mil"
    if name not in have:
        raise ConfigError(f"appearance tracker {name!r} is not in this OpenCV build (available: {have}); "
                          "install opencv-contrib-python-headless or choose mil.", key="appearance")
    fn = {"csrt": "TrackerCSRT_create", "kcf": "TrackerKCF_create", "mil": "TrackerMIL_create"}[name]
    return getattr(cv2, fn)  # type: ignore[no-any-return]


@dataclass(frozen=True)
class UgvSeed:
    """Where the UGV is in one frame: a point (its size is then estimated) or a box.

    Attributes:
        frame_id: the seed frame.
        xy_px: (2,) float64 centre in that frame's pixels (x right, y down).
        box_wh_px: (width, height) of the box in pixels, or None for a point seed.
    """

    frame_id: str
    xy_px: NDArray[np.float64]
    box_wh_px: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        xy = np.array(self.xy_px, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(xy)):
            raise DataFormatError(f"frame {self.frame_id}: UGV seed {xy.tolist()} is not finite.")
        xy.setflags(write=False)
        object.__setattr__(self, "xy_px", xy)
        if self.box_wh_px is not None and not (self.box_wh_px[0] >= 2 and self.box_wh_px[1] >= 2):
            raise DataFormatError(f"frame {self.frame_id}: UGV seed box {self.box_wh_px} must be at least 2x2 px.")

    @classmethod
    def from_box(cls, frame_id: str, x0: float, y0: float, x1: float, y1: float) -> UgvSeed:
        """A box seed from two corners (any order) in pixels."""
        xa, xb = sorted((x0, x1))
        ya, yb = sorted((y0, y1))
        return cls(frame_id, np.array([(xa + xb) / 2, (ya + yb) / 2]), (xb - xa, yb - ya))


@dataclass(frozen=True)
class UgvTrackerConfig:
    """Settings of :func:`track_ugv` (pixels are full-frame pixels unless "canvas")."""

    appearance: Appearance = "auto"
    """Appearance tracker on the canvas: csrt / kcf (opencv-contrib) or mil; auto = csrt if present."""
    point_box_px: float = 12.0
    """Box side assumed for a point seed when the vehicle cannot be segmented around it."""
    canvas_px: int = 256
    """Side of the ground-stabilised canvas."""
    canvas_target_px: float = 24.0
    """The vehicle's larger box side on the canvas (small vehicles are upsampled, at most max_upsample)."""
    max_upsample: float = 4.0
    """Largest canvas scale (canvas px per seed-frame px)."""
    large_canvas_frac: float = 0.25
    """A vehicle larger than this fraction of the canvas side at its own scale is shrunk to it."""
    min_scale: float = 0.02
    """Smallest canvas scale: a vehicle larger than a quarter of the canvas is shrunk to a
    quarter (area-averaged first, so that its texture does not alias), down to this scale."""
    min_contrast: float = 1.0
    """A seed box whose grey levels vary less than this (standard deviation, 0-255) has no
    texture to track and is refused."""
    recentre_frac: float = 0.22
    """The canvas is re-centred (and the tracker re-initialised) when the vehicle is this
    fraction of the canvas side away from its centre."""
    background_lags: tuple[int, ...] = (4, 7, 10, 14, 18)
    """Earlier frames (lags) whose per-pixel median on the canvas is the background."""
    background_lengths: float = 1.0
    """The shortest lag is stretched until the vehicle moves this many of its sizes in it ..."""
    max_background_lag: int = 60
    """... up to this many frames (the history kept)."""
    fg_sigma: float = 4.0
    """Foreground: difference above this many robust noise sigmas ..."""
    fg_min_level: float = 14.0
    """... and above this many grey levels (0-255, the largest channel difference)."""
    shadow_ratio: tuple[float, float] = (0.3, 0.92)
    """Foreground that is the background darkened by a ratio in this range in every channel ..."""
    shadow_chroma: float = 0.1
    """... with the channels' ratios this close is a shadow, not the vehicle (0: no shadow test)."""
    min_appearance: float = 0.55
    """A candidate needs this NCC with the template bank to be reported ok."""
    strong_appearance: float = 0.8
    """At or above this NCC a moving vehicle is accepted without motion evidence."""
    min_motion: float = 0.15
    """Share of the box's pixels that must be foreground while the vehicle moves."""
    appearance_drop: float = 0.12
    """An appearance this far below the median of recent ok frames (a partial occlusion, or
    a tracker sliding onto something else) needs a moving blob centred on the candidate."""
    max_jump: float = 0.5
    """A candidate further than this many vehicle sizes from the prediction needs motion evidence."""
    max_off_motion: float = 0.3
    """A moving vehicle's position may be at most this many vehicle sizes from the centre of
    the foreground around it (a tracker sliding off the vehicle leaves its blob)."""
    window_off_motion_px: float = 40.0
    """Vehicles drawn larger than this on the canvas are centred on the foreground around them,
    not on their whole blob (see ``_Evidence.off_motion``)."""
    leave_out_stood: LeaveOut | bool = "verdicts"
    """Where the places the vehicle was verified at in the lagged frames are left out of the
    background (:meth:`UgvTracker.leave_out_vehicle`): ``verdicts`` (the default) for the
    check that a moving vehicle sits on the centre of its blob (``_Evidence.off_motion``)
    only; ``everywhere`` for the blobs whose centres become candidate positions too; ``no``
    (or false; true is ``everywhere``) nowhere. A vehicle setting off is otherwise its own
    blob plus the trail it leaves where it stood, centred behind it, and is rejected as off its blob (the reported
    parked sequence of the localiser benchmark, own registration: 95.7 % inside with ``no``).
    ``everywhere`` places a vehicle that overlaps its old place at its part off it, a little
    ahead: the demo's executed tracks went from 0.65 to 1.27 px median error (D1)."""
    moving_canvas_px: float = 0.6
    """Predicted speed (canvas px / frame) above which motion evidence is expected."""
    bank_size: int = 10
    """Verified templates kept (the seed's always, the rest most recent first)."""
    seed_angles_deg: tuple[float, ...] = (-40.0, -25.0, -12.0, 12.0, 25.0, 40.0)
    """The seed template is also kept turned by these angles (the vehicle changes heading)."""
    bank_angles_deg: tuple[float, ...] = (-12.0, 12.0)
    """Each verified template is also kept turned by these angles."""
    bank_update: float = 0.7
    """Templates are added from frames verified at least this well."""
    gate_sizes: float = 1.5
    """Search gate radius around the prediction, in vehicle sizes ..."""
    gate_growth_px: float = 2.0
    """... plus this many canvas px per lost frame ..."""
    gate_turn: float = 0.04
    """... plus this times the speed (canvas px / frame) times the lost frames squared (a
    turning vehicle leaves the straight prediction quadratically), up to max_gate_sizes sizes."""
    max_gate_sizes: float = 4.0
    """Largest gate radius in vehicle sizes."""
    coast_frames: int = 15
    """Lost longer than this: the prediction stops moving (velocity decays to zero) ..."""
    lost_search: Literal["both", "centre", "prediction"] = "both"
    """... and the search alternates, frame by frame, between where the prediction stopped and
    under the frame's centre (``both``: a drone keeps its UGV in view, but not always centred;
    a UGV that stopped is still where it was), or only ``centre``, or only ``prediction``."""
    lost_reach_sizes: float = 0.5
    """A long loss puts the UGV where the coast stopped, but at most this many vehicle sizes
    past where it was last verified: a UGV that drove on would have come out and been seen
    moving; one that did not has most likely stopped near where it vanished (under a crown)."""
    scan_appearance: float = 0.7
    """During a long loss, each frame is also scanned whole for the vehicle
    (:meth:`UgvTracker.scan_frame`): the moving blobs of the frame's motion-compensated
    difference, each matched with the template bank and with the seed's templates. A blob
    whose lower match of the two reaches this (and that no other blob comes within
    ``ambiguity_margin`` of) is where that frame searches: a UGV re-entering the view far from
    both other search places is found as it moves (0: no scan)."""
    velocity_gain: float = 0.35
    """Weight of the newest displacement in the smoothed velocity."""
    max_speed_mps: float = 2.0
    """The UGV's top speed (a small field robot); a candidate implying more is never ``ok``
    (:mod:`registration.ugv_physics`; a flight's ``flight.json`` ``ugv`` block overrides)."""
    max_accel_mps2: float = 2.0
    """Its largest acceleration or braking."""
    max_turn_rate_dps: float = 120.0
    """Its largest turn rate (the centripetal acceleration of a turn is speed x turn rate)."""
    vehicle_length_m: float = 1.0
    """Its larger side: with no GSD known, the seed box's larger side is taken to be this long
    (stated in the output)."""
    position_noise_px: float = 2.0
    """Localisation noise at each end of a move (seed-frame px) ..."""
    position_noise_sizes: float = 0.15
    """... plus this many vehicle sizes: the slack of the physics gate."""
    max_counter_angle_deg: float = 100.0
    """Identity by motion: a candidate whose own motion since the previous frame (its patch
    found again in that frame) points more than this many degrees away from the vehicle's
    smoothed velocity is another vehicle (one passing the other way), never the UGV, whose
    heading turns gradually."""
    refresh_velocity_after: int = 3
    """Re-acquired after this many lost frames or more, the velocity restarts from the mean motion
    since the last verified position (shorter losses keep the smoothed one)."""
    ambiguity_margin: float = 0.1
    """Two verified candidates more than a vehicle size apart, within this confidence of each
    other and as near the prediction: the frame is ``lost`` with reason ``ambiguous``."""
    others_within_sizes: float = 6.0
    """Identity by following the others: while the vehicle is verified, every other moving
    object within this many vehicle sizes of it that looks like it (a look-alike) is followed
    from frame to frame by its own template; once it has moved a vehicle size, a candidate on
    it is that other vehicle, never the UGV (0: no such following) ..."""
    others_apart_sizes: float = 1.5
    """... objects nearer the vehicle than this many sizes are not started as others (they may
    be the vehicle's own trail or a fragment of it) ..."""
    others_unseen_frames: int = 20
    """... and an other whose template is not found for this many frames is forgotten."""

    def __post_init__(self) -> None:
        if self.lost_search not in ("both", "centre", "prediction"):
            raise ConfigError(f"lost_search must be both, centre or prediction; got {self.lost_search!r}.",
                              key="lost_search")
        if self.appearance not in ("auto", "csrt", "kcf", "mil"):
            raise ConfigError(f"appearance must be auto, csrt, kcf or mil; got {self.appearance!r}.",
                              key="appearance")
        if self.canvas_px < 64 or self.canvas_target_px < 8:
            raise ConfigError("canvas_px must be >= 64 and canvas_target_px >= 8.", key="canvas_px")
        if not 0 < self.min_scale <= 1 or self.min_contrast < 0:
            raise ConfigError("need 0 < min_scale <= 1 and min_contrast >= 0.", key="min_scale")
        if not 0 < self.min_appearance <= self.strong_appearance <= 1:
            raise ConfigError("need 0 < min_appearance <= strong_appearance <= 1.", key="min_appearance")
        if not self.background_lags or min(self.background_lags) < 1:
            raise ConfigError("background_lags must be positive frame lags.", key="background_lags")
        for key in ("max_speed_mps", "max_accel_mps2", "max_turn_rate_dps", "vehicle_length_m"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{key} must be a positive number, got {v!r}.", key=key,
                                  fix="give the UGV's limit in SI units (m/s, m/s², deg/s, m)")
        if not (self.others_within_sizes >= 0 and self.others_apart_sizes > 0 and self.others_unseen_frames >= 0):
            raise ConfigError("need others_within_sizes >= 0 (0: off), others_apart_sizes > 0 and "
                              "others_unseen_frames >= 0.", key="others_within_sizes")
        if isinstance(self.leave_out_stood, bool):  # YAML's true / false (and its 1.1 "no")
            object.__setattr__(self, "leave_out_stood", "everywhere" if self.leave_out_stood else "no")
        if self.leave_out_stood not in ("no", "verdicts", "everywhere"):
            raise ConfigError(f"leave_out_stood must be no, verdicts or everywhere, got {self.leave_out_stood!r}.",
                              key="leave_out_stood", fix="verdicts (the default) unless you are measuring it")
        if not (isinstance(self.scan_appearance, (int, float)) and 0 <= self.scan_appearance <= 1):
            raise ConfigError(f"scan_appearance must be in [0, 1] (NCC; 0: no scan), got {self.scan_appearance!r}.",
                              key="scan_appearance")
        if not (isinstance(self.lost_reach_sizes, (int, float)) and self.lost_reach_sizes >= 0):
            raise ConfigError(f"lost_reach_sizes must be >= 0 (vehicle sizes), got {self.lost_reach_sizes!r}.",
                              key="lost_reach_sizes")
        if not (self.position_noise_px >= 0 and self.position_noise_sizes >= 0):
            raise ConfigError("position_noise_px and position_noise_sizes must be >= 0.", key="position_noise_px")


# ------------------------------------------------------------------ helpers

def _grey(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img, dtype=np.uint8)


def _rgb(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.asarray(img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB), dtype=np.uint8)


def estimate_box_wh(img: NDArray[np.uint8], xy_px: NDArray[np.float64], default_px: float
                    ) -> tuple[float, float]:
    """(w, h) px of the object under a point seed: the connected region around ``xy_px``
    that differs in colour from the surrounding ring (Otsu threshold), else a square of
    ``default_px``."""
    r = int(round(2 * default_px))
    x, y = int(round(xy_px[0])), int(round(xy_px[1]))
    h, w = img.shape[:2]
    x0, y0, x1, y1 = max(x - r, 0), max(y - r, 0), min(x + r + 1, w), min(y + r + 1, h)
    patch = _rgb(img)[y0:y1, x0:x1].astype(np.float32)
    if patch.shape[0] < 5 or patch.shape[1] < 5:
        return default_px, default_px
    ring = np.concatenate([patch[0], patch[-1], patch[:, 0], patch[:, -1]])
    dist = np.linalg.norm(patch - np.median(ring, axis=0), axis=2)
    d8 = np.clip(dist * (255.0 / max(float(dist.max()), 1e-6)), 0, 255).astype(np.uint8)
    _, fg = cv2.threshold(d8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    py, px = y - y0, x - x0
    k = int(lab[py, px]) if 0 <= py < lab.shape[0] and 0 <= px < lab.shape[1] else 0
    if k == 0:
        return default_px, default_px
    bw, bh = float(stats[k, cv2.CC_STAT_WIDTH]), float(stats[k, cv2.CC_STAT_HEIGHT])
    x_k, y_k = int(stats[k, cv2.CC_STAT_LEFT]), int(stats[k, cv2.CC_STAT_TOP])
    touches = x_k == 0 or y_k == 0 or x_k + bw >= patch.shape[1] or y_k + bh >= patch.shape[0]
    if touches or not 0.3 * default_px <= max(bw, bh) <= 2.0 * default_px:
        return default_px, default_px  # the region runs into the surroundings: not an object
    return max(bw, 3.0), max(bh, 3.0)


def _ncc_best(window: NDArray[np.float32], bank: list[NDArray[np.float32]],
              allowed: NDArray[np.bool_] | None = None) -> tuple[float, NDArray[np.float64]]:
    """Best NCC of any bank template inside ``window`` and the match centre (window px);
    ``allowed`` (the score map's shape): the top-left positions that may match."""
    best, where = -1.0, np.array([window.shape[1] / 2, window.shape[0] / 2])
    for t in bank:
        if window.shape[0] < t.shape[0] or window.shape[1] < t.shape[1] or float(t.std()) < 1.0:
            continue
        score = cv2.matchTemplate(window, t, cv2.TM_CCOEFF_NORMED)
        if allowed is not None and allowed.shape == score.shape:
            score = np.where(allowed, score, -1.0).astype(np.float32)
        _, m, _, loc = cv2.minMaxLoc(score)
        if np.isfinite(m) and m > best:
            best = float(m)
            where = np.array([loc[0] + (t.shape[1] - 1) / 2, loc[1] + (t.shape[0] - 1) / 2])
    return best, where


@dataclass(frozen=True)
class _Candidate:
    xy: NDArray[np.float64]  # canvas px
    source: str
    appearance: float
    motion: float | None
    off_motion: float | None  # canvas px from the centre of the surrounding foreground
    seed_appearance: float  # NCC with the seed's templates only (they never drift)
    step: NDArray[np.float64] | None = None  # its own motion since the previous frame (canvas px)
    # the appearance tracker's box and the bank's best match in the gate landed on this same
    # spot (two searches of their own, by different means)
    agreed: bool = False


def _local_scale(M: NDArray[np.float64], at: NDArray[np.float64]) -> float:
    """The linear scale of ``M``'s inverse image about the target point ``at``: target px per
    source px there (the square root of the Jacobian's determinant)."""
    Minv = invert(M)
    p = apply_homography(Minv, np.array([at, at + [1.0, 0.0], at + [0.0, 1.0]]))
    det = abs(float(np.linalg.det(np.column_stack([p[1] - p[0], p[2] - p[0]]))))
    return 1.0 / math.sqrt(max(det, 1e-12))


def _area_averaged(img: NDArray[np.uint8], M: NDArray[np.float64], at: NDArray[np.float64]
                   ) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """``img`` area-averaged to about the scale ``M`` (canvas <- image) samples it at ``at``,
    when that shrinks it below 0.75 (OpenCV's warps sample, they do not average), and the
    (3, 3) image px <- result px; unchanged (identity) otherwise, or when the result would be
    under 2 px."""
    s = _local_scale(M, at)
    if s >= 0.75 or min(img.shape[:2]) * 1.25 * s < 2:
        return img, np.eye(3)
    f = min(1.0, 1.25 * s)
    out = np.asarray(cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    return out, np.diag([1 / f, 1 / f, 1.0])


_TURN_MARGIN = 0.02
""":meth:`UgvTracker.follow_turn` changes the measured heading only for a match better by this
(NCC): the turned templates of a small vehicle differ little, and noise must not turn it."""

_SCAN_VEHICLE_PX = 10.0
"""The long-loss scan (:meth:`UgvTracker.scan_frame`) looks at the frame at about this many px
per vehicle length (never above full resolution)."""


def _changed(diff: NDArray[np.float32], mask: NDArray[np.bool_], cfg: UgvTrackerConfig) -> NDArray[np.bool_] | None:
    """Where the absolute difference ``diff`` from a background, blurred 3 x 3, stands out of
    its own noise inside ``mask``: above ``fg_sigma`` robust sigmas (1.4826 median absolute
    deviations) and ``fg_min_level`` grey levels (None: 100 pixels or fewer to measure it on)."""
    blurred = np.asarray(cv2.GaussianBlur(diff.astype(np.float32), (3, 3), 0), dtype=np.float32)
    vals = blurred[mask]
    if vals.size <= 100:
        return None
    noise = 1.4826 * float(np.median(np.abs(vals - np.median(vals))))
    return np.asarray((blurred > max(cfg.fg_sigma * noise, cfg.fg_min_level)) & mask, dtype=bool)


def _median_background(st: NDArray[np.uint8], sn: NDArray[np.bool_],
                       valid: NDArray[np.bool_]) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Each canvas pixel's median over the lagged frames ``st`` (L, C, C, 3) that saw it (``sn``
    (L, C, C): the camera moves, and old frames cover less of the canvas), and where it is
    kept: in ``valid`` and seen by at least two."""
    cover = sn.sum(axis=0)
    vmask = valid & (cover >= 2)
    bg = np.median(st, axis=0).astype(np.float32)
    part = vmask & (cover < len(st))
    if part.any():
        bg[part] = np.nanmedian(np.where(sn[:, part][..., None], st[:, part].astype(np.float32), np.nan), axis=0)
    return bg, np.asarray(vmask, dtype=bool)


def _opened(fg: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``fg`` opened by 2 x 2 (single-pixel specks of noise removed)."""
    return np.asarray(cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)) > 0)


def _on_canvas(box: tuple[int, int, int, int], C: int, margin: int = 0) -> bool:
    """Whether the ``(x, y, w, h)`` box grown by ``margin`` px lies wholly on the (C, C) canvas."""
    x, y, w, h = box
    return x - margin >= 0 and y - margin >= 0 and x + w + margin <= C and y + h + margin <= C


def _box_at(xy: NDArray[np.float64], bw: int, bh: int) -> tuple[int, int, int, int]:
    """Integer ``(x, y, w, h)`` of a ``bw`` x ``bh`` box centred on ``xy`` (canvas px)."""
    return int(round(xy[0] - (bw - 1) / 2)), int(round(xy[1] - (bh - 1) / 2)), bw, bh


@dataclass
class _Evidence:
    """One frame's evidence on the canvas, and the verification of candidates."""

    cfg: UgvTrackerConfig
    grey: NDArray[np.uint8]  # (C, C) the frame on the canvas
    valid: NDArray[np.bool_]  # (C, C) canvas pixels inside the frame
    fg: NDArray[np.bool_] | None  # (C, C) stabilised foreground (None: no background yet)
    bg_grey: NDArray[np.uint8] | None  # (C, C) the median background, grey
    bank: list[NDArray[np.float32]]
    seed_bank: list[NDArray[np.float32]]
    pred: NDArray[np.float64]
    gate: float
    bw: int
    bh: int
    moving: bool
    lost_for: int
    level: float  # the median appearance of recent ok frames (0: too few yet)
    prev_grey: NDArray[np.uint8] | None = None  # (C, C) the previous frame on this canvas
    vel: NDArray[np.float64] | None = None  # the vehicle's heading velocity (canvas px / frame)
    bg_valid: NDArray[np.bool_] | None = None  # (C, C) where the background saw the ground
    last_ok: NDArray[np.float64] | None = None  # (2,) canvas px of the last verified position
    # (C, C) the foreground, and where its background saw the ground, with the vehicle's
    # verified places left out, for :meth:`off_motion` (None: the same as ``fg``)
    fg_out: NDArray[np.bool_] | None = None
    out_valid: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        fg = np.zeros((1, 1), bool) if self.fg is None else self.fg
        n, lab, stats, cents = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
        self.n_blobs: int = int(n)
        self.lab: NDArray[np.int32] = np.asarray(lab, dtype=np.int32)
        self.stats: NDArray[np.int32] = np.asarray(stats, dtype=np.int32)
        self.cents: NDArray[np.float64] = np.asarray(cents, dtype=np.float64)
        # the blobs of ``fg_out`` (those of ``fg`` where there is none), for :meth:`off_motion`
        self.judged: tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.float64]] = (self.lab, self.stats, self.cents)
        if self.fg_out is not None:
            _, lab, stats, cents = cv2.connectedComponentsWithStats(self.fg_out.astype(np.uint8), connectivity=8)
            self.judged = (np.asarray(lab, dtype=np.int32), np.asarray(stats, dtype=np.int32),
                           np.asarray(cents, dtype=np.float64))

    @property
    def size(self) -> float:
        return float(max(self.bw, self.bh))

    def blobs_near_prediction(self, n: int = 3) -> list[NDArray[np.float64]]:
        """Centroids of the (at most ``n``) vehicle-sized foreground blobs nearest the prediction, in the gate."""
        if self.fg is None:
            return []
        area = self.bw * self.bh
        blobs = [(float(np.linalg.norm(self.cents[i] - self.pred)), np.asarray(self.cents[i], dtype=np.float64))
                 for i in range(1, self.n_blobs) if 0.1 * area <= self.stats[i, cv2.CC_STAT_AREA] <= 4 * area]
        gate = self.gate if self.lost_for == 0 else np.inf
        return [c for d, c in sorted(blobs, key=lambda b: b[0])[:n] if d <= gate]

    def motion_share(self, xy: NDArray[np.float64]) -> float | None:
        """Share of the box at ``xy`` that is foreground (None: no background yet)."""
        if self.fg is None or not self.seen(xy):
            return None
        x, y, w, h = _box_at(xy, self.bw, self.bh)
        sub = self.fg[max(y, 0):max(y + h, 0), max(x, 0):max(x + w, 0)]
        return float(sub.mean()) if sub.size else 0.0

    def seen(self, xy: NDArray[np.float64], seen: NDArray[np.bool_] | None = None) -> bool:
        """Whether the background saw (nearly) all of the box at ``xy`` (by ``seen``, default
        ``bg_valid``): the camera moves, and where no earlier frame looked there is no
        foreground to tell."""
        x, y, w, h = _box_at(xy, self.bw, self.bh)
        if seen is None:
            seen = self.valid if self.bg_valid is None else self.bg_valid
        sub = seen[max(y, 0):max(y + h, 0), max(x, 0):max(x + w, 0)]
        return bool(sub.size == w * h and sub.mean() >= 0.9)

    def off_motion(self, xy: NDArray[np.float64], plain: bool = False) -> float | None:
        """Distance (canvas px) from ``xy`` to the centre of the moving vehicle: of the
        vehicle-sized foreground blob that covers most of its box, or -- for a vehicle drawn
        larger than ``window_off_motion_px`` on the canvas -- of the foreground in its box
        grown by a quarter on every side (None: no such blob, too little foreground, or so much
        that it is merged with something else). A large vehicle moves less than its size
        between the background's frames, so its blob also holds the trail it leaves there; a
        small one's blob is itself, and its centre is the sharper test. Where there is a
        ``fg_out``, the nearer of its blob's centre and ``fg``'s: a vehicle setting off is
        its blob plus its trail in ``fg`` and only itself in ``fg_out``, while one overlapping
        its old place is only its part off it in ``fg_out``, centred ahead. ``plain``: by
        ``fg`` alone."""
        if self.fg is None:
            return None
        x, y, w, h = _box_at(xy, self.bw, self.bh)
        if self.size <= self.cfg.window_off_motion_px:
            offs = [self.blob_off(xy, *self.judged)] if (
                self.fg_out is not None and not plain and self.seen(xy, self.out_valid)) else []
            if self.seen(xy):
                offs.append(self.blob_off(xy, self.lab, self.stats, self.cents))
            known = [o for o in offs if o is not None]
            return min(known) if known else None
        if not self.seen(xy):
            return None
        mx, my = w // 4, h // 4
        xa, ya = max(x - mx, 0), max(y - my, 0)
        win = self.fg[ya:max(y + h + my, 0), xa:max(x + w + mx, 0)]
        n = int(win.sum())
        if n < 0.15 * w * h or n > 0.85 * win.size:
            return None
        ys, xs = np.nonzero(win)
        return float(np.linalg.norm(np.array([xa + xs.mean(), ya + ys.mean()]) - xy))

    def blob_off(self, xy: NDArray[np.float64], lab: NDArray[np.int32], stats: NDArray[np.int32],
                 cents: NDArray[np.float64]) -> float | None:
        """Distance (canvas px) from ``xy`` to the centre of the vehicle-sized blob (of the
        labelling ``lab`` with its ``stats`` and ``cents``) that covers most of its box (None: no
        such blob, or one merged with something else, or a fragment)."""
        x, y, w, h = _box_at(xy, self.bw, self.bh)
        sub = lab[max(y, 0):max(y + h, 0), max(x, 0):max(x + w, 0)]
        ids, counts = np.unique(sub[sub > 0], return_counts=True)
        if not ids.size or counts.max() < 0.15 * w * h:
            return None
        b = int(ids[np.argmax(counts)])
        if not 0.25 * w * h <= stats[b, cv2.CC_STAT_AREA] <= 2.5 * w * h:
            return None  # merged with something else, or a fragment: no verdict
        return float(np.linalg.norm(cents[b] - xy))

    def candidate(self, xy: NDArray[np.float64], source: str, search: int = 2) -> _Candidate | None:
        """The best bank match within ``search`` px of ``xy`` (None: no box there on the canvas
        with at least 85 % of it in the frame)."""
        x, y, w, h = _box_at(xy, self.bw, self.bh)
        C = self.grey.shape[0]
        # the search window, clipped to the canvas; near the frame's edge only positions with
        # at least 85 % of the box in the frame may match
        xa, ya, xb, yb = max(x - search, 0), max(y - search, 0), min(x + w + search, C), min(y + h + search, C)
        if xb - xa < w or yb - ya < h:
            return None
        ii = cv2.integral(self.valid[ya:yb, xa:xb].astype(np.uint8))
        share = (ii[h:, w:] - ii[:-h, w:] - ii[h:, :-w] + ii[:-h, :-w]) / float(w * h)
        allowed = share >= 0.85
        if not allowed.any():
            return None
        app, where = _ncc_best(self.grey[ya:yb, xa:xb].astype(np.float32), self.bank, allowed)
        xy_ref = np.array([xa + where[0], ya + where[1]])
        x, y, w, h = _box_at(xy_ref, self.bw, self.bh)
        near = self.grey[max(y - 1, 0):y + h + 1, max(x - 1, 0):x + w + 1].astype(np.float32)
        seed_app, _ = _ncc_best(near, self.seed_bank)
        motion, off = self.motion_share(xy_ref), self.off_motion(xy_ref)
        step = self.own_step(xy_ref)
        if motion is not None and self.bg_grey is not None:
            # a ghost: the vehicle stood here in the background frames and has left; the
            # difference is then as vehicle-like in the background as in this frame
            bg_app, _ = _ncc_best(self.bg_grey[ya:yb, xa:xb].astype(np.float32), self.bank, allowed)
            if bg_app >= app - 0.05:
                motion, off = 0.0, None
        return _Candidate(xy_ref, source, app, motion, off, seed_app, step)

    def own_step(self, xy: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """The motion (canvas px) of the patch at ``xy`` since the previous frame: where the
        patch is found in that frame, within twice the vehicle's speed plus 3 px (None: no
        previous frame, the window leaves the canvas, or no clear match)."""
        if self.prev_grey is None or self.vel is None:
            return None
        x, y, w, h = _box_at(xy, self.bw, self.bh)
        r = int(np.ceil(2 * float(np.linalg.norm(self.vel)) + 3))
        C = self.grey.shape[0]
        if x - r < 0 or y - r < 0 or x + w + r > C or y + h + r > C or x < 0 or y < 0:
            return None
        patch = self.grey[y:y + h, x:x + w].astype(np.float32)
        if float(patch.std()) < 1.0:
            return None
        score = cv2.matchTemplate(self.prev_grey[y - r:y + h + r, x - r:x + w + r].astype(np.float32), patch,
                                  cv2.TM_CCOEFF_NORMED)
        _, m, _, loc = cv2.minMaxLoc(score)
        if not np.isfinite(m) or m < 0.5:
            return None
        return np.array([r - loc[0], r - loc[1]], dtype=np.float64)

    def counter_moving(self, c: _Candidate) -> str:
        """Why ``c`` moves against the vehicle's direction ("" when it does not, or cannot tell)."""
        if c.step is None or self.vel is None or self.lost_for > self.cfg.coast_frames:
            return ""
        v, st = float(np.linalg.norm(self.vel)), float(np.linalg.norm(c.step))
        if v < 1.5 * self.cfg.moving_canvas_px or st < 0.5 * v:
            return ""
        angle = math.degrees(math.acos(float(np.clip(np.dot(c.step, self.vel) / (st * v), -1, 1))))
        if angle <= self.cfg.max_counter_angle_deg:
            return ""
        return (f"{c.source} moves {angle:.0f} deg away from the vehicle's heading (step "
                f"{np.round(c.step, 1).tolist()}, vehicle {np.round(self.vel, 1).tolist()} canvas px): another vehicle")

    def verdict(self, c: _Candidate) -> tuple[float, str]:
        """(confidence in [0, 1], the reason it is not the vehicle or "")."""
        cfg = self.cfg
        dist = float(np.linalg.norm(c.xy - self.pred))
        wide = c.source == "motion" and self.lost_for > 0  # re-acquire a moving blob anywhere on the canvas
        if dist > self.gate + 2 and not wide:
            return 0.0, f"{c.source} position {dist:.0f} canvas px from the prediction (gate {self.gate:.0f})"
        app = max(c.appearance, 0.0)
        conf = float(np.clip((app - 0.3) / (cfg.strong_appearance - 0.3), 0, 1))
        if c.motion is not None and self.moving:
            conf *= 0.6 + 0.4 * min(1.0, c.motion / cfg.min_motion)
        if app < cfg.min_appearance:
            return conf, f"appearance match {app:.2f} < {cfg.min_appearance} (not the vehicle)"
        # its own motion is measured on one frame pair and can mislead; while tracking, a
        # candidate on the prediction is the vehicle by continuity (a look-alike beside it is
        # more than a third of a size away)
        against = "" if self.lost_for == 0 and dist < 0.35 * self.size else self.counter_moving(c)
        if against:
            return conf, against
        stayed = self.last_ok is not None and float(np.linalg.norm(c.xy - self.last_ok)) <= cfg.max_jump * self.size
        # what vouches for a candidate the appearance alone does not carry (a jump, a fall from
        # the recent level): a moving blob centred on it; or, where no background frame saw the
        # box (motion None: a large vehicle at the edge of a frame that follows it, or coming
        # out from under a crown), motion cannot tell, and a strong match to the bank and the
        # seed stands in for it. A box the background saw still (motion 0) is not moving.
        centred = c.off_motion is not None and c.off_motion <= cfg.max_off_motion * self.size and \
            c.motion is not None and c.motion >= cfg.min_motion
        # after a long loss the search looks under the frame's centre too, and a strong match
        # there that motion cannot vouch for must match the seed strongly as well: a ground
        # patch at 0.81 (0.77 with the seed) was otherwise taken, and held ok for 190 frames,
        # while the UGV was out of view (long run Seneca development seed 2)
        unseen_strong = c.motion is None and app >= cfg.strong_appearance and c.seed_appearance >= (
            cfg.strong_appearance if self.lost_for > cfg.coast_frames else cfg.min_appearance)
        # where the background did not see the box (so motion cannot tell; not before there is
        # a background at all), the appearance tracker and the bank's own search landing on
        # one spot at the prediction, which also looks like the seed, is continuity: a half
        # occluded large vehicle (300 px development seed 0: 0.66-0.80 against a level of 0.96
        # for 20 frames after a crown, the place right to a pixel). At least halfway from
        # min_appearance to strong_appearance, with the seed too: two searches can also agree on
        # a barely vehicle-like spot beside a vehicle under a crown (150 px development seed 1:
        # 0.56, a quarter of a size off, and the velocity it left sent the coast away)
        agreed = c.agreed and c.motion is None and self.fg is not None and dist <= 0.35 * self.size and \
            min(app, c.seed_appearance) >= (cfg.min_appearance + cfg.strong_appearance) / 2 and \
            self.lost_for <= cfg.coast_frames
        vouched = centred or unseen_strong or agreed
        if dist > cfg.max_jump * self.size and not stayed and not vouched:
            # a static look-alike on the ground never moves; the vehicle does (or stays put, where
            # it was last verified: it stopped): a jump must land on the centre of a moving blob
            return conf, (f"{c.source} jumps {dist:.0f} canvas px from the prediction without a moving blob "
                          f"there (foreground {0.0 if c.motion is None else c.motion:.2f})")
        if app < self.level - cfg.appearance_drop and not vouched:
            return conf, (f"appearance fell to {app:.2f} from a recent {self.level:.2f} (occluded?) without a "
                          "moving blob centred there")
        if self.moving and c.off_motion is not None and c.off_motion > cfg.max_off_motion * self.size:
            return conf, f"{c.off_motion:.1f} canvas px off the centre of the moving blob (drifting off the vehicle)"
        if self.moving and c.motion is not None and c.motion < cfg.min_motion and (
                app < cfg.strong_appearance or c.seed_appearance < cfg.min_appearance):
            return conf, (f"no motion where a moving vehicle is expected (foreground {c.motion:.2f} < "
                          f"{cfg.min_motion}, appearance {app:.2f}, {c.seed_appearance:.2f} with the seed)")
        # re-acquiring takes more: a strong match, or a match that also moves
        if self.lost_for > 0 and not agreed and (
                app < cfg.strong_appearance or c.seed_appearance < cfg.min_appearance) and (
                c.motion is None or c.motion < cfg.min_motion):
            fgs = "n/a" if c.motion is None else f"{c.motion:.2f}"
            return conf, (f"re-acquisition needs appearance >= {cfg.strong_appearance} or a moving match "
                          f"(appearance {app:.2f}, foreground {fgs})")
        return conf, ""


# ------------------------------------------------------------------ the localiser

@dataclass(frozen=True)
class CanvasView:
    """One frame warped onto the ground-stabilised canvas.

    Attributes:
        frame_id: the frame.
        M: (3, 3) float64 canvas px <- frame px.
        rgb: (C, C, 3) uint8 the frame on the canvas (black outside it).
        grey: (C, C) uint8 the same, grey.
        valid: (C, C) bool canvas pixels inside the frame.
        frame_wh: (width, height) of the frame in px.
    """

    frame_id: str
    M: NDArray[np.float64]
    rgb: NDArray[np.uint8]
    grey: NDArray[np.uint8]
    valid: NDArray[np.bool_]
    frame_wh: tuple[int, int]


#: tie-break bonus of each source: the tracker and moving blobs carry the most evidence
@dataclass
class _Other:
    """Another vehicle-like moving object near the UGV, followed by its own template (canvas px)."""

    pos: NDArray[np.float64]
    template: NDArray[np.float32]
    since: str  # the frame it was first seen in
    vel: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))
    start: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))
    unseen: int = 0  # frames since its template was last found

    @property
    def moved(self) -> float:
        """Canvas px between where it was first seen and where it is."""
        return float(np.linalg.norm(self.pos - self.start))


_SOURCE_BONUS = {"tracker": 0.03, "motion": 0.02, "template": 0.0, "prediction": -0.05}

#: a scored candidate: (1.0 verified / 0.0 rejected, confidence + source bonus, candidate,
#: confidence, the reason it was rejected or "")
Scored = tuple[float, float, _Candidate, float, str]


class UgvTracker:
    """The localiser of :func:`track_ugv` as a stateful estimator, in the manner of OpenCV's
    tracker API: :meth:`init` on the seed frame, then :meth:`update` once per later frame
    with the registration from the previous frame.

    :meth:`update` runs these phases, each callable on its own: :meth:`predict` (the
    constant-velocity prediction, re-centring the canvas), :meth:`to_canvas` (warp the
    frame), :meth:`foreground` (motion-compensated change detection), :meth:`evidence`,
    :meth:`candidates` and :meth:`rank` (propose and verify), then :meth:`accept`,
    :meth:`lose` or :meth:`coast_outside` (update the state, report the frame).

    Canvas px are those of the ground-stabilised canvas (C x C, ``C = canvas_px``), a
    similarity ``A`` of the seed frame's px.

    Attributes (set by :meth:`init`, advanced by :meth:`update`):
        cfg: the :class:`UgvTrackerConfig`; ``make`` builds appearance trackers.
        C: canvas side (px); ``centre`` (2,) its centre.
        wh: (w, h) of the vehicle in seed-frame px (the seed box, or estimated).
        k: canvas px per seed-frame px; ``bw``, ``bh`` the vehicle box on the canvas
            (px, at least 6); ``size`` the larger side.
        A: (3, 3) canvas px <- seed-frame px (scale and shift; shifted when re-centred).
        H_seed_from_cur: (3, 3) the last frame's px -> seed-frame px (chained registration).
        pos: (2,) the vehicle's position on the canvas (verified, or the prediction while lost).
        vel: (2,) smoothed velocity, canvas px / frame.
        lost_for: frames since the last verified position (0: tracking).
        levels: appearances (NCC) of the recent ok frames.
        seed_bank: the seed's templates (kept turned by ``seed_angles_deg``); ``recent``
            those of recent verified frames, newest first.
        history: recent frames and their ``H_seed_from_cur``, for the background.
        trk: the appearance tracker running on the canvas.
    """

    def __init__(self, config: UgvTrackerConfig | None = None, tracker_factory: TrackerFactory | None = None,
                 physics: UgvPhysics | None = None) -> None:
        """``tracker_factory`` builds the appearance tracker (default: OpenCV's, by
        ``config.appearance``; a ConfigError when this OpenCV build lacks it). ``physics``:
        the seed frame's ground scale and the frames' timestamps, for the physics gate
        (:mod:`registration.ugv_physics`; None: no gate, for callers without timestamps)."""
        self.cfg = cfg = config or UgvTrackerConfig()
        self.physics = physics
        self.motion: MotionGate | None = None
        self.t_now = 0.0
        self.make = tracker_factory or opencv_tracker(cfg.appearance)
        self.C = cfg.canvas_px
        self.centre = np.array([(self.C - 1) / 2, (self.C - 1) / 2])
        self.wh: tuple[float, float] = (cfg.point_box_px, cfg.point_box_px)
        self.k = 1.0
        self.bw = self.bh = 6
        self.size = 6.0
        self.A = np.eye(3)
        self.H_seed_from_cur = np.eye(3)
        self.pos = self.centre.copy()
        self.vel = np.zeros(2)
        self.omega = 0.0  # turn rate of the velocity (rad / frame, smoothed)
        self.heading = np.zeros(2)  # the identity check's velocity (fresh after a re-acquisition)
        self.last_ok = self.pos.copy()
        self.lost_for = 0
        self.levels: deque[float] = deque(maxlen=15)
        self.seed_bank: list[NDArray[np.float32]] = []
        self.recent: deque[list[NDArray[np.float32]]] = deque(maxlen=max(cfg.bank_size - 1, 1))
        self.history: deque[tuple[NDArray[np.uint8], NDArray[np.float64]]] = deque(
            maxlen=max(cfg.max_background_lag, max(cfg.background_lags)) + 1)
        # beside each history frame, the vehicle's verified position in it (seed px; None: not
        # verified there), which :meth:`foreground` leaves out of the background
        self.placed: deque[NDArray[np.float64] | None] = deque(maxlen=self.history.maxlen)
        self.trk: AppearanceTracker | None = None
        self.fg_valid = np.zeros((self.C, self.C), bool)  # where the last background saw the ground
        # the foreground, and where its background saw the ground, with the vehicle's verified
        # places left out (``leave_out_stood: verdicts``; None: the same as the foreground)
        self.fg_out: NDArray[np.bool_] | None = None
        self.out_valid: NDArray[np.bool_] | None = None
        self.others: list[_Other] = []  # other look-alike vehicles near the UGV (identity)
        self.parked: NDArray[np.float64] | None = None  # seed px where a long coast stopped
        # where this frame of a long loss searches: under the frame's "centre", where the coast
        # stopped ("parked"), or "" (not a long loss)
        self.searching: Literal["", "centre", "parked", "scan"] = ""
        # the recent whole frames (grey) and their H_seed_from_cur, for the long-loss scan
        self.frames: deque[tuple[NDArray[np.uint8], NDArray[np.float64]]] = deque(
            maxlen=max(cfg.background_lags) + 1)

    # ------------------------------------------------------------ geometry of the canvas

    def canvas_from_seed(self, anchor_seed_xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """(3, 3) canvas px <- seed-frame px: scale ``k`` with ``anchor_seed_xy`` (2,) at the centre."""
        k, centre = self.k, self.centre
        return np.array([[k, 0, centre[0] - k * anchor_seed_xy[0]], [0, k, centre[1] - k * anchor_seed_xy[1]],
                         [0, 0, 1.0]])

    def warp(self, img: NDArray[np.uint8], M: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """``img`` warped by ``M`` (canvas <- image) onto the (C, C) canvas, and where it is
        valid. When the canvas shrinks the image (a large vehicle, or a camera that has
        descended since the seed) the image is first area-averaged to about the canvas scale (OpenCV's warps sample, they do not
        average), so that fine texture does not alias."""
        C = self.C
        img, S = _area_averaged(img, M, self.centre)
        M = compose(M, S)
        can = cv2.warpPerspective(img, M, (C, C), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
        valid = cv2.warpPerspective(np.full(img.shape[:2], 255, np.uint8), M, (C, C), flags=cv2.INTER_NEAREST)
        return np.asarray(can, dtype=np.uint8), valid > 0

    def box_at(self, xy: NDArray[np.float64]) -> tuple[int, int, int, int]:
        """Integer ``(x, y, w, h)`` of the vehicle box centred on ``xy`` (canvas px)."""
        return _box_at(xy, self.bw, self.bh)

    def templates_at(self, grey: NDArray[np.uint8], xy: NDArray[np.float64], angles: tuple[float, ...]
                     ) -> list[NDArray[np.float32]]:
        """The box at ``xy`` of the (C, C) canvas ``grey``, and the same turned by each angle
        (degrees) about its centre, so that the bank follows the vehicle's heading changes
        ([]: the box is not wholly on the canvas)."""
        x, y, w, h = self.box_at(xy)
        if not _on_canvas((x, y, w, h), self.C):
            return []
        out = [grey[y:y + h, x:x + w].astype(np.float32)]
        cx, cy = x + (w - 1) / 2, y + (h - 1) / 2
        for a in angles:
            R = cv2.getRotationMatrix2D((cx, cy), a, 1.0)
            R[:, 2] -= (x, y)
            out.append(cv2.warpAffine(grey, R, (w, h), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REPLICATE).astype(np.float32))
        return out

    def restart_tracker(self, view: CanvasView) -> None:
        """A new appearance tracker on ``view``, at the vehicle box around ``pos``."""
        trk = self.make()
        trk.init(view.rgb, self.box_at(self.pos))
        self.trk = trk

    def report(self, view: CanvasView, xy_can: NDArray[np.float64], status: UgvStatus, conf: float, reason: str,
               meta: dict[str, Any]) -> UgvObservation:
        """The observation of ``view``'s frame: ``xy_can`` (canvas px) and the box around it
        mapped back to frame px (``meta["box_px"]`` = ``[x0, y0, x1, y1]``)."""
        Minv = invert(view.M)
        xy = apply_homography(Minv, xy_can[None])[0]
        x, y, w, h = self.box_at(xy_can)
        corners = apply_homography(Minv, np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], float))
        meta = {**meta, "box_px": [round(float(v), 2) for v in (*corners.min(0), *corners.max(0))]}
        return UgvObservation(view.frame_id, xy, status, SOURCE, float(np.clip(conf, 0, 1)), reason, meta)

    # ------------------------------------------------------------ the two verbs

    def init(self, seed: UgvSeed, image: NDArray[np.uint8]) -> UgvObservation:
        """Start on the seed frame ``image`` ((H, W, 3) RGB or (H, W) grey uint8): size the
        vehicle (a point seed is segmented, :func:`estimate_box_wh`), centre the canvas on
        it, take the seed templates and start the appearance tracker. Raises a
        DataFormatError when the seed box has no texture to track."""
        cfg = self.cfg
        img0 = _rgb(image)
        self.wh = wh = seed.box_wh_px or estimate_box_wh(img0, seed.xy_px, cfg.point_box_px)
        # small vehicles are enlarged to canvas_target_px; one that would fill more than a
        # quarter of the canvas at its own scale is shrunk to a quarter (down to min_scale)
        fit = min(1.0, cfg.large_canvas_frac * self.C / max(wh))
        self.k = float(np.clip(max(cfg.canvas_target_px / max(wh), fit), cfg.min_scale, cfg.max_upsample))
        self.bw, self.bh = max(int(round(wh[0] * self.k)), 6), max(int(round(wh[1] * self.k)), 6)
        self.size = float(max(self.bw, self.bh))
        self.A = self.canvas_from_seed(seed.xy_px)  # canvas <- seed frame px (a pure scale + shift)
        self.H_seed_from_cur = np.eye(3)
        M = compose(self.A, self.H_seed_from_cur)
        can_rgb, valid = self.warp(img0, M)
        view = CanvasView(seed.frame_id, M, can_rgb, _grey(can_rgb), valid, (img0.shape[1], img0.shape[0]))
        self.pos = self.centre.copy()
        self.seed_bank = self.templates_at(view.grey, self.pos, cfg.seed_angles_deg)
        self.seed_grey = view.grey.copy()
        self.seed_dir: float | None = None
        self.turned: dict[int, list[NDArray[np.float32]]] = {}  # the seed's templates turned, by 5 degrees
        self.turn: float | None = None  # the heading change since the seed (deg) that follow_turn measured
        where = (f"frame {seed.frame_id}: the seed box at {np.round(seed.xy_px, 1).tolist()} "
                 f"({wh[0]:.0f} x {wh[1]:.0f} px)")
        if not self.seed_bank:
            raise DataFormatError(f"{where} does not fit on the {self.C} px canvas at scale {self.k:.3f}.",
                                  fix="draw the box tightly round the vehicle, or raise tracks.localiser.canvas_px")
        x, y, w, h = (int(v) for v in np.round([seed.xy_px[0] - wh[0] / 2, seed.xy_px[1] - wh[1] / 2, *wh]))
        patch = _grey(img0)[max(y, 0):max(y + max(h, 1), 1), max(x, 0):max(x + max(w, 1), 1)]
        contrast = float(patch.std()) if patch.size else 0.0
        if contrast < cfg.min_contrast or float(self.seed_bank[0].std()) < min(cfg.min_contrast, 0.5):
            raise DataFormatError(f"{where} has no texture to track: its grey levels vary by {contrast:.2f} "
                                  f"(standard deviation, 0-255; at least {cfg.min_contrast:g} is needed).",
                                  fix="check that the seed lies on the vehicle in this frame (not on flat ground "
                                      "or a saturated patch); draw the box round the whole vehicle")
        self.recent.clear()
        self.restart_tracker(view)
        self.vel = np.zeros(2)
        self.omega = 0.0
        self.heading = np.zeros(2)  # the identity check's velocity (fresh after a re-acquisition)
        self.last_ok = self.pos.copy()  # canvas px of the last verified position
        self.lost_for = 0
        self.levels.clear()
        self.history.clear()
        self.placed.clear()
        self.others = []
        self.parked = None
        self.searching = ""
        self.frames.clear()
        self.frames.append((_grey(img0), self.H_seed_from_cur.copy()))
        self.remember(img0, M)
        self.placed[-1] = self.seed_xy(self.pos)
        meta: dict[str, Any] = {"init": True, "seed": "box" if seed.box_wh_px else "point",
                                "box_wh_px": [round(float(v), 2) for v in wh]}
        if self.physics is not None:
            scale = self.physics.scale.resolved(max(wh), cfg.vehicle_length_m)
            assert scale.gsd_m is not None
            self.motion = MotionGate(scale, cfg.max_speed_mps, cfg.max_accel_mps2, math.radians(cfg.max_turn_rate_dps),
                                     (cfg.position_noise_px + cfg.position_noise_sizes * max(wh)) * scale.gsd_m)
            self.t_now = self.physics.time_of(seed.frame_id)
            self.motion.verified(self.t_now, np.asarray(seed.xy_px, dtype=np.float64))
            meta["physics"] = self.motion.describe()
        return self.report(view, self.pos, UgvStatus.OK, 1.0, "", meta)

    def seed_xy(self, xy_can: NDArray[np.float64]) -> NDArray[np.float64]:
        """(2,) seed-frame px of the canvas point ``xy_can`` (the canvas is ``A`` of them)."""
        return apply_homography(invert(self.A), np.asarray(xy_can, dtype=np.float64)[None])[0]

    def follow_others(self, ev: _Evidence) -> None:
        """Move every other vehicle (:attr:`others`) to where its own template matches best
        (NCC at least ``min_appearance``) within half a vehicle size plus its speed of its
        constant-velocity prediction, unless that is nearer the UGV's prediction while the UGV
        is tracked (the UGV keeps a doubtful match; a lost UGV's prediction is a guess, and a
        follower that stops where the UGV was lost stays followed); its velocity is smoothed and kept to a vehicle's pace (a third of a
        size a frame). An other not found, or off the canvas, coasts, slowing, and is forgotten
        after ``others_unseen_frames``: the canvas jumps while a lost UGV is searched for under
        the frame's centre, and a follower forgotten then was taken for the UGV when it came to
        where the UGV had stopped (convoy development seed 1).

        Written here because the trackers we use follow one target: this is the multi-object
        part of identity (a look-alike that has been followed is not taken for the UGV when
        it comes to where the UGV was)."""
        kept: list[_Other] = []
        for o in self.others:
            guess = o.pos + o.vel
            reach = int(np.ceil(0.5 * ev.size + float(np.linalg.norm(o.vel))))
            found = None
            x, y, w, h = _box_at(guess, ev.bw, ev.bh)
            app, where = 0.0, np.zeros(2)
            xa, ya = max(x - reach, 0), max(y - reach, 0)
            xb, yb = min(x + w + reach, self.C), min(y + h + reach, self.C)
            if xb - xa >= w and yb - ya >= h:  # else off the canvas: not searched
                app, where = _ncc_best(ev.grey[ya:yb, xa:xb].astype(np.float32), [o.template])
            if app >= self.cfg.min_appearance:
                at = np.array([xa + where[0], ya + where[1]])
                if self.lost_for > 0 or float(np.linalg.norm(at - ev.pred)) >= float(np.linalg.norm(at - guess)):
                    found = at
            if found is not None:
                v = 0.6 * o.vel + 0.4 * (found - o.pos)
                o.vel = v * min(1.0, 0.33 * ev.size / max(float(np.linalg.norm(v)), 1e-9))
                o.pos, o.unseen = found, 0
                fx, fy, fw, fh = _box_at(found, ev.bw, ev.bh)
                if _on_canvas((fx, fy, fw, fh), self.C) and app >= self.cfg.bank_update:
                    o.template = ev.grey[fy:fy + fh, fx:fx + fw].astype(np.float32)
            else:
                o.pos, o.vel, o.unseen = guess, 0.8 * o.vel, o.unseen + 1
            if o.unseen <= self.cfg.others_unseen_frames:
                kept.append(o)
        self.others = kept

    def others_gate(self, ev: _Evidence, scored: list[Scored]) -> list[Scored]:
        """``scored`` with every verified candidate within three quarters of a vehicle size of
        a followed other rejected (it is that vehicle), sorted again. Only others that have
        moved at least a vehicle size since they were first seen and were found in the last 5
        frames count; the radius allows for a template that settled off the other's centre.
        While the UGV is tracked and such an other is within half a size of its prediction
        too, position cannot tell them apart and continuity decides."""
        movers = [o for o in self.others if o.moved >= ev.size and o.unseen <= 5]
        if not movers:
            return scored
        out: list[Scored] = []
        for verified, rank_conf, cand, conf, why in scored:
            if verified == 1.0:
                for o in movers:
                    if float(np.linalg.norm(cand.xy - o.pos)) > 0.75 * ev.size or (
                            self.lost_for == 0 and float(np.linalg.norm(o.pos - ev.pred)) <= 0.5 * ev.size):
                        continue
                    verified, why = 0.0, (f"{cand.source} is on another vehicle, followed since frame {o.since} "
                                          f"({float(np.linalg.norm(o.pos - ev.pred)):.0f} canvas px from the "
                                          "prediction)")
                    break
            out.append((verified, rank_conf, cand, conf, why))
        out.sort(key=lambda s: (s[0], s[1]), reverse=True)
        return out

    def spawn_others(self, ev: _Evidence, frame_id: str) -> None:
        """After a verified frame: forget the others now on the UGV (within half a size), and
        start following every moving blob between ``others_apart_sizes`` and
        ``others_within_sizes`` sizes of it that looks like the UGV (bank NCC at least
        ``strong_appearance`` near it: a look-alike, not a patch of ground) and that no other
        holds."""
        cfg = self.cfg
        if cfg.others_within_sizes <= 0 or ev.fg is None:
            return
        size, area = ev.size, ev.bw * ev.bh
        self.others = [o for o in self.others if float(np.linalg.norm(o.pos - self.pos)) > 0.5 * size]
        for i in range(1, ev.n_blobs):
            if not 0.2 * area <= ev.stats[i, cv2.CC_STAT_AREA] <= 3 * area:
                continue
            b = np.asarray(ev.cents[i], dtype=np.float64)
            d = float(np.linalg.norm(b - self.pos))
            if not cfg.others_apart_sizes * size < d <= cfg.others_within_sizes * size or \
                    any(float(np.linalg.norm(b - o.pos)) <= size for o in self.others):
                continue
            x, y, w, h = _box_at(b, ev.bw, ev.bh)
            m = int(np.ceil(0.25 * size))
            if not _on_canvas((x, y, w, h), self.C, m):
                continue
            app, where = _ncc_best(ev.grey[y - m:y + h + m, x - m:x + w + m].astype(np.float32), ev.bank)
            if app < cfg.strong_appearance:
                continue
            at = np.array([x - m + where[0], y - m + where[1]])
            x, y, w, h = _box_at(at, ev.bw, ev.bh)
            if not _on_canvas((x, y, w, h), self.C):
                continue
            self.others.append(_Other(at, ev.grey[y:y + h, x:x + w].astype(np.float32), frame_id, start=at.copy()))

    def physics_gate(self, scored: list[Scored]) -> list[Scored]:
        """``scored`` with every verified candidate whose move since the last verified
        position the UGV cannot make (:meth:`MotionGate.check`) rejected with that reason,
        sorted again."""
        if self.motion is None:
            return scored
        out: list[Scored] = []
        for verified, rank_conf, cand, conf, why in scored:
            if verified == 1.0:
                why = self.motion.check(self.t_now, self.seed_xy(cand.xy))
                if why:
                    verified = 0.0
            out.append((verified, rank_conf, cand, conf, why))
        out.sort(key=lambda s: (s[0], s[1]), reverse=True)
        return out

    def update(self, frame_id: str, image: NDArray[np.uint8], H_prev_from_cur: NDArray[np.float64]
               ) -> UgvObservation:
        """The next frame: ``image`` as in :meth:`init`, ``H_prev_from_cur`` (3, 3) mapping its
        px into the previous frame's (finite; a cut chain is the caller's ``missing``).
        Returns the frame's observation, ``ok`` or ``lost`` with the reason."""
        if self.trk is None:
            raise RuntimeError("UgvTracker.update() before init()")
        if self.physics is not None:
            self.t_now = self.physics.time_of(frame_id)
        self.H_seed_from_cur = compose(self.H_seed_from_cur, np.asarray(H_prev_from_cur, dtype=np.float64))
        img = _rgb(image)
        grey = _grey(img)
        self.frames.append((grey, self.H_seed_from_cur.copy()))
        self.search_lost(grey)
        pred, recentred = self.predict()
        view = self.to_canvas(frame_id, img)
        pred_frame = apply_homography(invert(view.M), pred[None])[0]
        fg, bg_grey = self.foreground(view)
        self.remember(img, view.M)
        if recentred:  # the tracker's coordinates moved: it restarts at this frame's answer
            trk_ok, trk_box = False, None
        else:
            trk_ok, trk_box = self.trk.update(view.rgb)
        ev = self.evidence(view, pred, fg, bg_grey)
        self.follow_others(ev)
        scored = self.others_gate(ev, self.physics_gate(self.rank(ev, self.candidates(ev, trk_ok, trk_box))))
        meta: dict[str, Any] = {"gate_canvas_px": round(ev.gate, 1), "lost_for": self.lost_for,
                                "others": len(self.others)}
        C = self.C
        if not np.all(view.valid[int(np.clip(pred[1], 0, C - 1)), int(np.clip(pred[0], 0, C - 1))]) or \
                not bool(inside_image(pred_frame, *view.frame_wh)):
            return self.coast_outside(view, pred, pred_frame, meta)
        if scored and scored[0][0] == 1.0:
            rival = self.rival(ev, scored)
            if rival:
                return self.lose(view, pred, scored, meta, recentred, why=rival)
            obs = self.accept(view, ev, scored[0], meta, recentred)
            self.spawn_others(ev, view.frame_id)
            return obs
        return self.lose(view, pred, scored, meta, recentred)

    # ------------------------------------------------------------ the phases of update

    def search_lost(self, grey: NDArray[np.uint8]) -> None:
        """Lost for longer than ``coast_frames`` (``grey`` the current frame): the coasted
        prediction means little by now. Where the frame's scan (:meth:`scan_frame`) finds a
        moving blob that looks like the vehicle, the search goes there. Otherwise, by
        ``lost_search``: ``both`` searches, frame by frame in turn, under the frame's centre
        (:meth:`search_from_centre`) and where the coast stopped (a UGV that stopped is still
        there; a drone keeps its UGV in view but not always centred); ``centre`` only the one,
        ``prediction`` only the other."""
        cfg = self.cfg
        height, width = grey.shape[:2]
        self.searching = ""
        if cfg.lost_search == "prediction" or self.lost_for <= cfg.coast_frames:
            return
        if self.parked is None:  # where the coast stopped, within lost_reach_sizes of the last verified
            ahead = self.pos - self.last_ok
            reach = cfg.lost_reach_sizes * self.size
            far = float(np.linalg.norm(ahead))
            self.parked = self.seed_xy(self.last_ok + (ahead * (reach / far) if far > reach else ahead))
        hit = self.scan_frame(grey) if cfg.scan_appearance > 0 else None
        if hit is not None:
            self.searching = "scan"
            self.pos = apply_homography(compose(self.A, self.H_seed_from_cur), hit[None])[0]
            self.vel = np.zeros(2)
        elif cfg.lost_search == "centre" or (self.lost_for - cfg.coast_frames) % 2 == 1:
            self.search_from_centre(width, height)
            self.searching = "centre"
        else:
            self.searching = "parked"
            self.pos = apply_homography(self.A, self.in_frame(self.parked, width, height)[None])[0]
            self.vel = np.zeros(2)

    def scan_frame(self, grey: NDArray[np.uint8]) -> NDArray[np.float64] | None:
        """Where in the whole current frame ``grey`` the lost vehicle moves, if anywhere: (2,)
        frame px, or None.

        The canvas sees only some ten vehicle sizes around one place, and a UGV that left the
        view while lost comes back wherever the drone's framing lets it (long run Seneca: 450
        px from the frame's centre and as far from where its coast stopped, for 70 frames).
        The frame is taken at about ``_SCAN_VEHICLE_PX`` px per vehicle; the per-pixel median
        of the frames ``background_lags`` before, warped onto it through the chained
        registration, is the background; the vehicle-sized blobs of the difference (as in
        :meth:`foreground`) are the moving objects. Each is matched, at the canvas's scale,
        with the template bank and with the seed's templates. Ground patches that textured
        ground and parallax make move can match the bank well but not the seed (0.68 at best
        against 0.76-0.85 for the vehicle there), so a blob is scored by the lower of the two
        and needs ``scan_appearance``; a second blob more than a vehicle size away within
        ``ambiguity_margin`` of it makes the scan decline (identity is then the canvas's job).
        Hand-written because it reuses the canvas's registration chain and template banks."""
        cfg = self.cfg
        lagged = [self.frames[-1 - lag] for lag in cfg.background_lags if lag < len(self.frames)]
        if len(lagged) < 2:
            return None
        M = compose(self.A, self.H_seed_from_cur)  # canvas <- current frame
        h, w = grey.shape[:2]
        mid = np.array([(w - 1) / 2, (h - 1) / 2])
        vehicle_px = self.size / _local_scale(M, apply_homography(M, mid[None])[0])  # frame px
        f = min(1.0, _SCAN_VEHICLE_PX / max(vehicle_px, 1e-6))
        S = np.diag([f, f, 1.0])
        sw, sh = max(int(round(w * f)), 1), max(int(round(h * f)), 1)
        shrink = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
        cur = cv2.resize(grey, (sw, sh), interpolation=shrink).astype(np.float32)
        cur_from_seed = invert(self.H_seed_from_cur)
        stack, seen = [], np.ones((sh, sw), bool)
        for g, H_seed_from_lag in lagged:
            small = cv2.resize(g, (sw, sh), interpolation=shrink)
            W = compose(S, compose(cur_from_seed, compose(H_seed_from_lag, invert(S))))
            stack.append(cv2.warpPerspective(small, W, (sw, sh), flags=cv2.INTER_LINEAR).astype(np.float32))
            seen &= cv2.warpPerspective(np.full((sh, sw), 255, np.uint8), W, (sw, sh), flags=cv2.INTER_NEAREST) > 0
        seen = cv2.erode(seen.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        changed = _changed(np.abs(cur - np.median(np.stack(stack), axis=0)), seen, cfg)
        if changed is None:
            return None
        n, _, stats, cents = cv2.connectedComponentsWithStats(_opened(changed).astype(np.uint8), connectivity=8)
        area = (vehicle_px * f) ** 2 * min(self.bw, self.bh) / max(self.bw, self.bh)
        bank, seed_bank = self.banks()
        r = int(np.ceil(1.5 * self.size))
        scored: list[tuple[float, NDArray[np.float64]]] = []
        for j in range(1, n):
            if not 0.2 * area <= stats[j, cv2.CC_STAT_AREA] <= 3.0 * area:
                continue
            at = cents[j] / f  # frame px
            q = apply_homography(M, at[None])[0]
            T = np.array([[1.0, 0, r - q[0]], [0, 1.0, r - q[1]], [0, 0, 1.0]])
            win = cv2.warpPerspective(grey, compose(T, M), (2 * r + 1, 2 * r + 1),
                                      flags=cv2.INTER_LINEAR).astype(np.float32)
            seed_app, _ = _ncc_best(win, seed_bank)
            if seed_app < cfg.scan_appearance:
                continue
            app, _ = _ncc_best(win, bank)
            scored.append((min(app, seed_app), at))
        if not scored:
            return None
        scored.sort(key=lambda s: s[0], reverse=True)
        best, at = scored[0]
        for other, xy in scored[1:]:
            if other >= best - cfg.ambiguity_margin and float(np.linalg.norm(xy - at)) > vehicle_px:
                return None
        return at if best >= cfg.scan_appearance else None

    def in_frame(self, seed_xy: NDArray[np.float64], width: int, height: int) -> NDArray[np.float64]:
        """(2,) seed-frame px of ``seed_xy`` moved onto the current ``width`` x ``height``
        frame's nearest edge pixel (unchanged when it is inside already), where a long loss
        searches when the coast stopped outside the frame: a UGV that left the frame while it
        was lost comes back in where it left, as the drone
        follows it (long run development seed 1 re-entered 20 px from where its coast had
        stopped outside, and was found only 136 frames later, far from both search places)."""
        at = apply_homography(invert(self.H_seed_from_cur), np.asarray(seed_xy, dtype=np.float64)[None])[0]
        inside = np.array([np.clip(at[0], 0.0, width - 1.0), np.clip(at[1], 0.0, height - 1.0)])
        if np.array_equal(inside, at):
            return np.asarray(seed_xy, dtype=np.float64)
        return apply_homography(self.H_seed_from_cur, inside[None])[0]

    def search_from_centre(self, width: int, height: int) -> None:
        """The search restarts under the frame's centre (the physics gate still bounds how far
        a re-acquisition may be from the last verified position)."""
        M = compose(self.A, self.H_seed_from_cur)
        self.pos = apply_homography(M, np.array([[(width - 1) / 2, (height - 1) / 2]]))[0]
        self.vel = np.zeros(2)

    def predict(self) -> tuple[NDArray[np.float64], bool]:
        """The constant-velocity prediction ``pos + vel`` (canvas px), and whether the canvas
        was re-centred on it first: when it is more than ``recentre_frac`` of the canvas from
        the centre, ``A`` and ``pos`` shift so that it is at the centre (a pure shift of the
        ground frame)."""
        pred = self.pos + self.vel
        if float(np.max(np.abs(pred - self.centre))) > self.cfg.recentre_frac * self.C:
            shift = self.centre - pred
            self.A = compose(np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]]), self.A)
            self.pos, pred = self.pos + shift, pred + shift
            self.last_ok = self.last_ok + shift
            for o in self.others:
                o.pos, o.start = o.pos + shift, o.start + shift
            return pred, True
        return pred, False

    def to_canvas(self, frame_id: str, img: NDArray[np.uint8]) -> CanvasView:
        """The (H, W, 3) RGB frame ``img`` on the canvas, through ``A`` and ``H_seed_from_cur``."""
        M = compose(self.A, self.H_seed_from_cur)  # canvas <- current frame
        can_rgb, valid = self.warp(img, M)
        return CanvasView(frame_id, M, can_rgb, _grey(can_rgb), valid, (img.shape[1], img.shape[0]))

    def remember(self, img: NDArray[np.uint8], M: NDArray[np.float64]) -> None:
        """Keep the frame ``img`` (``M``: canvas <- frame px) for later backgrounds: only the
        part that can reach the canvas before it leaves the history (the canvas's preimage
        grown by two canvas sides on every side), area-averaged to the canvas's scale when that
        is coarser (so that long histories of large frames stay small)."""
        C = self.C
        span = np.array([[-2 * C, -2 * C], [3 * C, -2 * C], [3 * C, 3 * C], [-2 * C, 3 * C]], dtype=np.float64)
        pre = apply_homography(invert(M), span)
        h, w = img.shape[:2]
        # at least one pixel, even when the canvas lies wholly off the frame (a long loss
        # searching where the coast stopped): the history keeps one entry per frame
        x0, y0 = (int(np.clip(np.floor(v), 0, lim - 1)) for v, lim in zip(pre.min(0), (w, h), strict=True))
        x1, y1 = (int(np.clip(np.ceil(v), lo + 1, lim)) for v, lo, lim in zip(pre.max(0), (x0, y0), (w, h),
                                                                               strict=True))
        crop = img[y0:y1, x0:x1]
        T = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1.0]])  # frame <- crop
        crop, S = _area_averaged(crop, compose(M, T), self.centre)
        T = compose(T, S)  # frame <- the kept (possibly shrunk) crop
        self.history.append((np.ascontiguousarray(crop), compose(self.H_seed_from_cur, T)))
        self.placed.append(None)  # :meth:`accept` fills it in once the frame is verified

    def lags(self) -> list[int]:
        """The background's frame lags: ``background_lags``, stretched so that the shortest is
        at least the frames the vehicle takes to move ``background_lengths`` of its size at
        its current speed (a large or slow vehicle would otherwise stay in its own background),
        at most ``max_background_lag``; unstretched while it stands."""
        cfg = self.cfg
        speed = float(np.linalg.norm(self.vel))
        if speed < cfg.moving_canvas_px and self.lost_for > 0 and len(self.history) > cfg.max_background_lag:
            # lost while standing: it may be starting off, slowly, and would stay in a short
            # background (the frames of its stop); the longest lags
            stretch = cfg.max_background_lag / max(cfg.background_lags)
        elif speed < cfg.moving_canvas_px:  # standing (or not yet measured): nothing to stretch for
            return sorted(cfg.background_lags)
        else:
            stretch = max(1.0, cfg.background_lengths * self.size / speed / min(cfg.background_lags))
        return sorted({min(int(round(lag * stretch)), cfg.max_background_lag) for lag in cfg.background_lags})

    def foreground(self, view: CanvasView) -> tuple[NDArray[np.bool_] | None, NDArray[np.uint8] | None]:
        """Motion-compensated change detection on ``view``: the background is the per-pixel
        median of the earlier frames at :meth:`lags` warped onto this canvas (of those that
        saw each pixel); the
        foreground is where ``view`` differs from it by more than ``fg_sigma`` robust noise
        sigmas and ``fg_min_level`` grey levels. Returns ((C, C) bool foreground, (C, C)
        grey background), None for either while there is too little history. With
        ``leave_out_stood: verdicts`` it also keeps, in ``fg_out`` / ``out_valid``, the
        foreground of a background that leaves out where the vehicle stood
        (:meth:`leave_out_vehicle`); ``everywhere`` returns that one."""
        cfg = self.cfg
        self.fg_out, self.out_valid = None, None
        lags = [lag for lag in self.lags() if lag <= len(self.history)]
        if len(lags) < 2:  # too little history for the stretched lags yet
            lags = [lag for lag in cfg.background_lags if lag <= len(self.history)]
        if len(lags) < 2:
            return None, None
        stack, seen, stood = [], [], []
        for lag in lags:
            im, Hs = self.history[-lag]
            lag_can, v = self.warp(im, compose(self.A, Hs))
            stack.append(lag_can)
            seen.append(v)
            stood.append(self.leave_out_vehicle(self.placed[-lag] if lag <= len(self.placed) else None))
        st, sn = np.stack(stack), np.stack(seen)
        bg, vmask = _median_background(st, sn, view.valid)
        cur = view.rgb.astype(np.float32)
        fg = self.changed_from(cur, bg, vmask)
        squares = [r for r in stood if r is not None]
        if squares:
            # only inside the squares' bounding box does the left-out background differ (each
            # pixel's median is its own): the rest is the plain one's
            x0, y0 = min(r[0] for r in squares), min(r[1] for r in squares)
            x1, y1 = max(r[2] for r in squares), max(r[3] for r in squares)
            sn_out = sn[:, y0:y1, x0:x1].copy()
            for k, r in enumerate(stood):
                if r is not None:
                    sn_out[k, r[1] - y0:r[3] - y0, r[0] - x0:r[2] - x0] = False
            bg_out, vmask_out = bg.copy(), vmask.copy()
            bg_out[y0:y1, x0:x1], vmask_out[y0:y1, x0:x1] = _median_background(
                st[:, y0:y1, x0:x1], sn_out, view.valid[y0:y1, x0:x1])
            fg_out = self.changed_from(cur, bg_out, vmask_out)
            if cfg.leave_out_stood == "everywhere":
                bg, vmask, fg = bg_out, vmask_out, fg_out
            else:
                self.fg_out, self.out_valid = fg_out, vmask_out
        bg_grey = _grey(np.clip(bg, 0, 255).astype(np.uint8))
        if fg is None:
            return None, bg_grey
        self.fg_valid = vmask
        return fg, bg_grey

    def changed_from(self, cur: NDArray[np.float32], bg: NDArray[np.float32],
                     vmask: NDArray[np.bool_]) -> NDArray[np.bool_] | None:
        """The foreground of the canvas ``cur`` against the background ``bg`` inside ``vmask``:
        :func:`_changed`, less :meth:`cast_shadow`, opened (None: too little to measure on)."""
        fg = _changed(np.abs(cur - bg).max(axis=2), vmask, self.cfg)
        if fg is None:
            return None
        if self.cfg.shadow_chroma > 0:
            fg &= ~self.cast_shadow(cur, bg)
        return _opened(fg)

    def leave_out_vehicle(self, at: NDArray[np.float64] | None) -> tuple[int, int, int, int] | None:
        """The canvas square ``(x0, y0, x1, y1)`` round the vehicle's verified position ``at``
        in one lagged frame (seed px; None: not verified) that holds its box at any heading,
        which ``leave_out_stood`` marks unseen there: the vehicle is not background (None: off,
        not verified, or too large). Otherwise, once it
        moves off, the place it stood in the lagged frames differs from the ground it shows now,
        and its blob is the vehicle plus that trail, centred behind it (parked look-alike
        reported sequence, with its own registration: turning as it set off, its blob's centre
        was 14-17 canvas px behind it for 20 frames, and the vehicle was lost for 30). Only for
        a vehicle drawn at most ``window_off_motion_px`` on the canvas, whose blob is itself
        (a larger one is judged on the foreground around it, see ``_Evidence.off_motion``)."""
        if self.cfg.leave_out_stood == "no" or at is None or self.size > self.cfg.window_off_motion_px:
            return None
        c = apply_homography(self.A, at[None])[0]
        r = 0.5 * math.hypot(self.bw, self.bh) + 2.0
        C = self.C
        x0, y0 = (int(np.clip(np.floor(v - r), 0, C)) for v in c)
        x1, y1 = (int(np.clip(np.ceil(v + r) + 1, 0, C)) for v in c)
        return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None

    def cast_shadow(self, cur: NDArray[np.float32], bg: NDArray[np.float32]) -> NDArray[np.bool_]:
        """(C, C) where ``cur`` is the background in shadow: every channel darkened by a ratio
        in ``shadow_ratio`` and the ratios within ``shadow_chroma`` of each other (a shadow
        keeps the ground's colour; a vehicle replaces it). A vehicle's own shadow moves with
        it; without this its blob's centre would sit between the two."""
        lo, hi = self.cfg.shadow_ratio
        ratio = cur / np.maximum(bg, 1.0)
        r = cv2.blur(ratio, (3, 3))
        spread = r.max(axis=2) - r.min(axis=2)
        return np.asarray((r.min(axis=2) >= lo) & (r.max(axis=2) <= hi) & (spread <= self.cfg.shadow_chroma)
                          & (bg.mean(axis=2) >= 24.0), dtype=bool)

    def turn_now(self) -> float | None:
        """The vehicle's heading change since the seed (degrees, image y down): the direction of
        its velocity against the one it first moved in while it moves, else what
        :meth:`follow_turn` last measured (None: unknown)."""
        if self.seed_dir is not None and float(np.linalg.norm(self.vel)) >= 1.5 * self.cfg.moving_canvas_px:
            d = math.degrees(math.atan2(float(self.vel[1]), float(self.vel[0])) - self.seed_dir)
            return (d + 180.0) % 360.0 - 180.0
        return self.turn

    def seed_at(self, deg: int) -> list[NDArray[np.float32]]:
        """The seed's box turned by ``deg`` (a multiple of 5) degrees, cached ([] off the canvas)."""
        deg = (deg + 180) % 360 - 180
        if deg not in self.turned:
            # image y points down: a clockwise turn on screen is a negative OpenCV angle
            self.turned[deg] = self.templates_at(self.seed_grey, self.centre, (-float(deg),))[1:]
        return self.turned[deg]

    def turned_seed(self) -> list[NDArray[np.float32]]:
        """The seed's templates turned by the vehicle's heading change since the seed
        (:meth:`turn_now`, to 5 degrees, and 10 degrees either side): they never drift, as the
        seed's do not, and they follow a turn of any size, a U-turn included ([] while the
        heading is unknown or within 8 degrees)."""
        d = self.turn_now()
        if d is None or abs(d) <= 8.0:
            return []
        key = int(round(d / 5.0)) * 5
        return [t for a in (key - 10, key, key + 10) for t in self.seed_at(a)]

    def banks(self) -> tuple[list[NDArray[np.float32]], list[NDArray[np.float32]]]:
        """(the template bank, its seed part): the seed's templates and :meth:`turned_seed`, then
        the recent verified frames' templates."""
        seed_bank = [*self.seed_bank, *self.turned_seed()]
        return [*seed_bank, *(t for ts in self.recent for t in ts)], seed_bank

    def follow_turn(self, grey: NDArray[np.uint8], xy: NDArray[np.float64],
                    valid: NDArray[np.bool_] | None = None) -> None:
        """Measure the heading change at the verified position ``xy`` (canvas px) of the canvas
        ``grey``: the seed's box turned by :meth:`turn_now` and by 10 and 20 degrees either side,
        each matched within a quarter of a vehicle size; the best, when it beats the current
        angle by ``_TURN_MARGIN``, is the new :attr:`turn`. Only where the window lies wholly
        on the frame (``valid``, the canvas's pixels the frame covers): a vehicle half out of
        view matches turned templates by its visible half only. A vehicle that turns while slow or
        standing (a skid-steer robot pivots in place) has no velocity to tell its heading by
        (300 px reported sequence: a 180-degree turn over 80 frames at walking pace took the
        seed's match from 0.8 to 0.2-0.5, and the vehicle was lost for 60 frames). Hand-written:
        a rotation search over the cached turned seed, which no OpenCV tracker exposes."""
        d = self.turn_now()
        base = 0 if d is None else int(round(d / 5.0)) * 5
        x, y, w, h = self.box_at(xy)
        m = int(np.ceil(0.25 * self.size))
        rows, cols = slice(max(y - m, 0), y + h + m), slice(max(x - m, 0), x + w + m)
        if valid is not None and not bool(valid[rows, cols].all()):
            return
        win = grey[rows, cols].astype(np.float32)
        scores = {a: _ncc_best(win, self.seed_at(a))[0] for a in (base - 20, base - 10, base, base + 10, base + 20)}
        best = max(scores, key=lambda a: scores[a])
        self.turn = float(best if scores[best] > scores[base] + _TURN_MARGIN else base)

    def evidence(self, view: CanvasView, pred: NDArray[np.float64], fg: NDArray[np.bool_] | None,
                 bg_grey: NDArray[np.uint8] | None) -> _Evidence:
        """The frame's evidence: the template bank, the search gate around ``pred`` (canvas px;
        ``gate_sizes`` vehicle sizes, growing ``gate_growth_px`` per lost frame up to
        ``max_gate_sizes``), whether the vehicle is moving, and the recent appearance level."""
        cfg, size = self.cfg, self.size
        bank, seed_bank = self.banks()
        n = self.lost_for
        gate = min(cfg.gate_sizes * size + cfg.gate_growth_px * n + cfg.gate_turn * float(np.linalg.norm(self.vel)) * n * n,
                   cfg.max_gate_sizes * size)
        moving = float(np.linalg.norm(self.vel)) > cfg.moving_canvas_px and self.lost_for <= cfg.coast_frames
        level = float(np.median(self.levels)) if len(self.levels) >= 3 else 0.0
        prev_grey = None
        if len(self.history) >= 2:
            im, Hs = self.history[-2]
            prev_grey = _grey(self.warp(im, compose(self.A, Hs))[0])
        return _Evidence(cfg, view.grey, view.valid, fg, bg_grey, bank, seed_bank, pred, gate, self.bw, self.bh,
                         moving=moving, lost_for=self.lost_for, level=level, prev_grey=prev_grey,
                         vel=self.heading.copy(), bg_valid=None if fg is None else self.fg_valid,
                         last_ok=self.last_ok.copy(), fg_out=None if fg is None else self.fg_out,
                         out_valid=None if fg is None else self.out_valid)

    def candidates(self, ev: _Evidence, trk_ok: bool, trk_box: Any) -> list[_Candidate | None]:
        """Candidate positions: the appearance tracker's box (when it reports one, ``(x, y,
        w, h)`` canvas px), the moving blobs near the prediction, the best template match in
        the gate (re-acquisition and a check on the tracker) and the prediction itself.
        None: a candidate not fully on the canvas."""
        cands: list[_Candidate | None] = []
        if trk_ok and trk_box is not None:
            tx, ty, tw, th = (float(v) for v in trk_box)
            # refined by the template bank within a tenth of the vehicle's size (at least 2 px):
            # on a large vehicle the tracker lags behind it
            cands.append(ev.candidate(np.array([tx + (tw - 1) / 2, ty + (th - 1) / 2]), "tracker",
                                      search=max(2, int(0.1 * ev.size))))
        for blob_xy in ev.blobs_near_prediction():
            cands.append(ev.candidate(blob_xy, "motion", search=3))
        cands.append(ev.candidate(ev.pred, "template", search=int(np.ceil(ev.gate))))
        cands.append(ev.candidate(ev.pred, "prediction", search=0))
        trk, tpl = cands[0], cands[-2]
        if trk is not None and tpl is not None and trk.source == "tracker" and \
                float(np.linalg.norm(trk.xy - tpl.xy)) <= max(2.0, 0.1 * ev.size):
            cands[0], cands[-2] = replace(trk, agreed=True), replace(tpl, agreed=True)
        return cands

    @staticmethod
    def rank(ev: _Evidence, cands: list[_Candidate | None]) -> list[Scored]:
        """The candidates verified (:meth:`_Evidence.verdict`) and sorted best first: verified
        before rejected, then by confidence plus a small bonus per source, which prefers the
        tracker and moving blobs on ties (they carry the most evidence)."""
        scored: list[Scored] = []
        for cand in cands:
            if cand is None:
                continue
            conf, why = ev.verdict(cand)
            scored.append((0.0 if why else 1.0, conf + _SOURCE_BONUS[cand.source], cand, conf, why))
        scored.sort(key=lambda s: (s[0], s[1]), reverse=True)
        return scored

    def rival(self, ev: _Evidence, scored: list[Scored]) -> str:
        """Why the verified winner cannot be told from another verified candidate ("" when it
        can): one more than a vehicle size away, within ``ambiguity_margin`` of its confidence
        and about as near the prediction (motion continuity does not choose either)."""
        best = scored[0]
        d_best = float(np.linalg.norm(best[2].xy - ev.pred))
        for other in scored[1:]:
            if other[0] != 1.0:
                break
            apart = float(np.linalg.norm(other[2].xy - best[2].xy))
            d_other = float(np.linalg.norm(other[2].xy - ev.pred))
            if apart > ev.size and other[3] >= best[3] - self.cfg.ambiguity_margin and \
                    abs(d_other - d_best) < 0.5 * ev.size:
                return (f"ambiguous: two vehicle-like candidates {apart:.0f} canvas px apart ({best[2].source} "
                        f"{best[3]:.2f}, {other[2].source} {other[3]:.2f}), as near the prediction")
        return ""

    def accept(self, view: CanvasView, ev: _Evidence, best_scored: Scored, meta: dict[str, Any],
               recentred: bool) -> UgvObservation:
        """A verified winner: move there, update the velocity (only while tracking, not on
        re-acquisition), re-initialise the appearance tracker unless it won, and add the
        winner's templates to the bank when it verified well (:meth:`bank_worthy`)."""
        cfg = self.cfg
        _, _, best, conf, _ = best_scored
        step = best.xy - self.pos
        if self.lost_for == 0:
            new_vel = (1 - cfg.velocity_gain) * self.vel + cfg.velocity_gain * step
            if min(float(np.linalg.norm(new_vel)), float(np.linalg.norm(self.vel))) > cfg.moving_canvas_px:
                turn = math.atan2(float(self.vel[0] * new_vel[1] - self.vel[1] * new_vel[0]),
                                  float(np.dot(self.vel, new_vel)))
                self.omega = (1 - cfg.velocity_gain) * self.omega + cfg.velocity_gain * turn
            else:
                self.omega = 0.0
            self.vel = new_vel
            self.heading = (1 - cfg.velocity_gain) * self.heading + cfg.velocity_gain * step
        elif self.lost_for > cfg.coast_frames:  # re-acquired after a long loss: the mean motion since
            # the last verified position says nothing of its heading now (long run Seneca: it had
            # turned round while out of view, and the next frames refused it as moving against
            # itself); the patch's own step since the previous frame, or none
            self.heading = np.zeros(2) if best.step is None else np.asarray(best.step, dtype=np.float64)
            self.vel = self.heading.copy()
        else:  # re-acquired: the heading is the mean motion since the last verified position, and so
            # is the velocity after a loss of several frames (the coasted one was a guess for that long)
            self.heading = (best.xy - self.last_ok) / (self.lost_for + 1)
            if self.lost_for >= cfg.refresh_velocity_after:
                self.vel = self.heading.copy()
        self.pos = best.xy
        self.last_ok = self.pos.copy()
        self.placed[-1] = self.seed_xy(self.pos)
        self.parked = None
        meta.update({"winner": best.source, "appearance": round(best.appearance, 3),
                     "foreground": None if best.motion is None else round(best.motion, 3)})
        reacquired = self.lost_for > 0
        self.lost_for = 0
        if self.motion is not None:
            speed = self.motion.verified(self.t_now, self.seed_xy(self.pos))
            meta["speed_mps"] = None if speed is None else round(speed, 3)
        if best.source != "tracker" or reacquired or recentred:
            self.restart_tracker(view)
        self.levels.append(best.appearance)
        self.follow_turn(view.grey, self.pos, view.valid)
        if self.seed_dir is None and len(self.levels) >= 5 and not reacquired and \
                float(np.linalg.norm(self.vel)) >= 1.5 * cfg.moving_canvas_px:
            self.seed_dir = math.atan2(float(self.vel[1]), float(self.vel[0]))  # the seed's heading, nearly
        if self.bank_worthy(ev, best):
            ts = self.templates_at(view.grey, self.pos, cfg.bank_angles_deg)
            if ts:
                self.recent.appendleft(ts)
        if reacquired:
            meta["reacquired"] = True
        return self.report(view, self.pos, UgvStatus.OK, conf, "", meta)

    def bank_worthy(self, ev: _Evidence, best: _Candidate) -> bool:
        """Whether the winner's patch may join the template bank: a strong match (``bank_update``,
        and near the recent level), with the seed too, and -- while the vehicle moves -- on
        the centre of its moving blob, so that no template of the ground gets in."""
        cfg = self.cfg
        return bool(best.appearance >= max(cfg.bank_update, ev.level - cfg.appearance_drop / 2) and (
            best.seed_appearance >= cfg.min_appearance) and (
            best.motion is None or not ev.moving or (
                best.motion >= cfg.min_motion and (off := ev.off_motion(best.xy, plain=True)) is not None
                and off <= 0.5 * cfg.max_off_motion * self.size)))

    def coast(self, pred: NDArray[np.float64]) -> None:
        """One more lost frame: the position coasts on the prediction, the velocity turning at
        the turn rate ``omega`` it had; after ``coast_frames`` the velocity decays."""
        self.lost_for += 1
        if self.lost_for > self.cfg.coast_frames:
            self.vel *= 0.8
            self.omega = 0.0
        else:  # along the arc it was turning on (a constant turn rate)
            c, s_ = math.cos(self.omega), math.sin(self.omega)
            self.vel = np.array([c * self.vel[0] - s_ * self.vel[1], s_ * self.vel[0] + c * self.vel[1]])
        self.pos = pred

    def lose(self, view: CanvasView, pred: NDArray[np.float64], scored: list[Scored], meta: dict[str, Any],
             recentred: bool, why: str = "") -> UgvObservation:
        """No candidate verified (or two that cannot be told apart, ``why``): ``lost`` at the
        prediction, with the reason (by default the best candidate's)."""
        self.coast(pred)
        why = why or (scored[0][4] if scored else "no candidate inside the canvas")
        meta["best_rejected"] = scored[0][2].source if scored else None
        if recentred:
            self.restart_tracker(view)
        at, where = self.shown()
        return self.report(view, at, UgvStatus.LOST, scored[0][3] if scored else 0.0, f"{why}; {where}", meta)

    def shown(self) -> tuple[NDArray[np.float64], str]:
        """The position a lost frame reports (canvas px) and how it was come by: the
        motion-compensated prediction; during a long loss, on the frames that search where the
        coast stopped, that place, also when it is outside the frame (a large vehicle's centre
        can be: 300 px development seed 2 was held inside its box so, and lost it when moved
        onto the edge); on the frames that search under the frame's centre, the frame's centre.
        Reporting where the coast stopped on those too was tried and not kept: it held a UGV
        stopped under a crown (long Brighton development seed 0, 70.4 to 98.5 % inside), but
        lost one that drove on while the drone followed it (the reported 300 px sequence, 87.9
        to 78.4 %); which of the two the drone is seeing cannot be told while it is hidden."""
        if self.searching == "parked" and self.parked is not None:
            return apply_homography(self.A, self.parked[None])[0], "position is where the coast stopped"
        if self.searching == "centre":
            return self.pos, "position is the frame's centre, searched this frame"
        if self.searching == "scan":
            return self.pos, "position is a moving blob like the vehicle found in the whole frame, searched this frame"
        return self.pos, "position is the motion-compensated prediction"

    def coast_outside(self, view: CanvasView, pred: NDArray[np.float64], pred_frame: NDArray[np.float64],
                      meta: dict[str, Any]) -> UgvObservation:
        """The prediction (canvas px; ``pred_frame`` (2,) the same in frame px) is outside the
        frame: ``lost``, coasting, whatever the candidates say."""
        self.coast(pred)
        return self.report(view, self.shown()[0], UgvStatus.LOST, 0.0, "the predicted position is outside the "
                           f"frame ({np.round(pred_frame, 1).tolist()}); coasting", meta)


def track_ugv(frame_ids: list[str], load: Callable[[str], NDArray[np.uint8]],
              H_prev_from_next: Callable[[str, str], NDArray[np.float64] | None], seed: UgvSeed,
              config: UgvTrackerConfig | None = None, *, tracker_factory: TrackerFactory | None = None,
              physics: UgvPhysics | None = None) -> dict[str, UgvObservation]:
    """The UGV's position in every frame from ``seed`` on (see the module docstring).

    A :class:`UgvTracker` is initialised on the seed frame and updated frame by frame
    until the registration chain is cut.

    Args:
        frame_ids: frames in time order; frames before the seed are ``missing``.
        load: frame id -> (H, W, 3) RGB or (H, W) grey uint8 image.
        H_prev_from_next: (prev, next) -> 3x3 float64 ``H_prev_from_next`` mapping the
            next frame's pixels into the previous one's (the registration), or None
            where the chain is cut (the rest of the track is then ``missing``).
        seed: a point or a box in the seed frame.
        config: :class:`UgvTrackerConfig`.
        tracker_factory: builds the appearance tracker (default: OpenCV's, by
            ``config.appearance``); tests pass their own.
        physics: the seed frame's ground scale and the frames' timestamps: no ``ok`` frame
            then implies a ground motion the UGV cannot make (``udav tracks`` always gives
            it; None: no physics gate).

    Returns:
        frame id -> :class:`UgvObservation` (source ``"track"``): ``ok`` with the
        verified position, ``lost`` with the coasting prediction and the reason, or
        ``missing``. ``confidence`` is the verification score in [0, 1]; ``meta``
        holds the box ``[x0, y0, x1, y1]`` (frame px), the NCC, the foreground share
        and which source won.
    """
    tracker = UgvTracker(config, tracker_factory, physics)
    if seed.frame_id not in frame_ids:
        raise DataFormatError(f"seed frame {seed.frame_id!r} is not among the {len(frame_ids)} frames.")
    start = frame_ids.index(seed.frame_id)
    out: dict[str, UgvObservation] = {f: missing(f, SOURCE, f"before the seed frame {seed.frame_id}")
                                      for f in frame_ids[:start]}
    out[seed.frame_id] = tracker.init(seed, load(seed.frame_id))
    prev = seed.frame_id
    cut = ""
    for fid in frame_ids[start + 1:]:
        if cut:
            out[fid] = missing(fid, SOURCE, cut)
            continue
        H = H_prev_from_next(prev, fid)
        if H is None or not np.all(np.isfinite(H)):
            cut = f"registration chain cut between {prev} and {fid}; track ends"
            out[fid] = missing(fid, SOURCE, cut)
            continue
        out[fid] = tracker.update(fid, load(fid), H)
        prev = fid
    return out
