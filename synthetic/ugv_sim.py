"""Synthetic UGV video over a real photo, with ground truth (benchmarks and tests).

A camera moves over a still photo (the ground plane) with a homography per frame:
translation that loosely follows the vehicle, rotation, a zoom and a slight tilt, plus
hand-held jitter. A vehicle sprite drawn by code (a dark body, four wheels, a light
sensor deck) drives a curvy path on the ground, with a stop, and changes heading; its
image size follows the zoom. On the ground sit a canopy shadow (the frame is darkened
there) and a tree crown pasted *over* the vehicle (a partial occlusion) on its path.
Frames get motion blur from the image motion, exposure flicker, sensor noise and JPEG
compression; they are kept JPEG-encoded in memory and decoded on demand.

Everything is drawn from one ``numpy.random.Generator(seed)``; the ground truth is
the vehicle's axis-aligned box per frame and the true ``H_prev_from_next``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from registration.geometry import compose, invert
from scenes.coords import apply_homography
from scenes.errors import DataFormatError


@dataclass(frozen=True)
class SimConfig:
    """Sequence settings; "px" are frame pixels at the start, "photo px" the photo's."""

    width: int = 1280
    height: int = 720
    n_frames: int = 220
    seed: int = 0
    vehicle_px: float = 10.0
    """Vehicle length in the first frame."""
    photo_px_per_px: float = 1.0
    """Camera scale at the start (photo px per frame px)."""
    zoom: float = 0.6
    """Scale at the end relative to the start (< 1: the camera descends, the vehicle grows)."""
    speed_px: float = 2.2
    """Vehicle speed (first-frame px per frame)."""
    rotation_deg: float = 15.0
    """Amplitude of the camera's rotation."""
    tilt: float = 2e-5
    """Amplitude of the perspective terms (per frame px)."""
    jitter_px: float = 1.5
    """Hand-held camera shake (px, per frame)."""
    shadow: bool = True
    occlusion: bool = True
    blur: bool = True
    noise: float = 2.0
    jpeg_quality: int = 90
    twin: bool = False
    """A second vehicle of the same look and size on the same road, driving it the other way
    in the other lane (``twin_offset`` lengths beside it): the two pass each other half-way."""
    twin_offset: float = 1.6
    twin_meets: str = "middle"
    """Where the two pass: ``middle`` (half-way through the sequence) or ``crown`` (where the
    vehicle goes under the tree crown: the twin passes while it is hidden)."""
    twin_mode: str = "oncoming"
    """``oncoming`` (above), ``convoy`` (it follows in the same lane, ``twin_lag`` frames
    behind: where the vehicle was then) or ``parked`` (it stands ``twin_offset`` lengths beside
    the road where the vehicle passes at the meeting frame)."""
    twin_lag: int = 30
    stop_at: float | None = None
    """Where the stop starts (share of the sequence; None: at random between 35 and 50 %)."""
    stop_frames: int | None = None
    """How long the vehicle stands still (None: a 14th of the sequence)."""
    u_turn_at: float | None = None
    """A 180-degree turn over ``u_turn_frames`` frames starting at this share of the sequence."""
    u_turn_frames: int = 40
    shadow_lengths: float = 3.5
    """Radius of the canopy shadow (vehicle lengths): a large one is sun to shade for good."""
    crown_lengths: float = 0.8
    """Radius of the tree crown (vehicle lengths)."""
    crown_side: float = 0.35
    """How far the crown's centre sits beside the path (vehicle lengths; 0: right over it)."""
    own_shadow: bool = False
    """The vehicles cast a shadow on the ground (their outline, darkened by 0.45, 0.3 lengths
    towards the sun)."""

    def __post_init__(self) -> None:
        if self.twin_meets not in ("middle", "crown"):
            raise ValueError(f"twin_meets must be 'middle' or 'crown', got {self.twin_meets!r}")
        if self.twin_mode not in ("oncoming", "convoy", "parked"):
            raise ValueError(f"twin_mode must be 'oncoming', 'convoy' or 'parked', got {self.twin_mode!r}")
        stop = self.stop_frames if self.stop_frames is not None else max(self.n_frames // 14, 1)
        if self.twin and self.twin_mode == "convoy" and self.twin_lag <= stop:
            raise ValueError(f"twin_lag ({self.twin_lag}) must exceed the stop ({stop} frames), or the "
                             "follower drives into the vehicle")


@dataclass(frozen=True)
class SimSequence:
    """A rendered sequence and its ground truth.

    Attributes:
        frame_ids: ``f0000`` ...
        jpeg: the frames, JPEG-encoded (decode with :meth:`load`).
        boxes_px: (N, 4) float64 true box ``x0, y0, x1, y1`` (frame px) of the vehicle.
        H_photo_from_frame: (N, 3, 3) the camera of each frame.
        occluded: (N,) share of the vehicle hidden by the crown.
        shadowed: (N,) share of the vehicle under the canopy shadow.
        config: what made it.
        twin_boxes_px: (N, 4) the twin's true box (``config.twin``), else None.
    """

    frame_ids: list[str]
    jpeg: list[bytes]
    boxes_px: NDArray[np.float64]
    H_photo_from_frame: NDArray[np.float64]
    occluded: NDArray[np.float64]
    shadowed: NDArray[np.float64]
    config: SimConfig
    events: dict[str, list[int]] = field(default_factory=dict)
    twin_boxes_px: NDArray[np.float64] | None = None

    def load(self, frame_id: str) -> NDArray[np.uint8]:
        """(H, W, 3) RGB uint8 of one frame."""
        buf = np.frombuffer(self.jpeg[self.frame_ids.index(frame_id)], np.uint8)
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataFormatError(f"frame {frame_id}: its JPEG does not decode.")
        return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)

    def true_H(self, prev: str, nxt: str) -> NDArray[np.float64]:
        """The true ``H_prev_from_next``."""
        i, j = self.frame_ids.index(prev), self.frame_ids.index(nxt)
        return compose(invert(self.H_photo_from_frame[i]), self.H_photo_from_frame[j])

    @property
    def centres_px(self) -> NDArray[np.float64]:
        return np.column_stack([(self.boxes_px[:, 0] + self.boxes_px[:, 2]) / 2,
                                (self.boxes_px[:, 1] + self.boxes_px[:, 3]) / 2])


def _blob(rng: np.random.Generator, radius: float, n: int = 24) -> NDArray[np.float64]:
    """(n, 2) a smooth random closed blob around (0, 0)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = radius * (1 + 0.18 * np.sin(2 * a + rng.uniform(0, 6)) + 0.12 * np.sin(3 * a + rng.uniform(0, 6)))
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def _vehicle_parts(length: float) -> list[tuple[NDArray[np.float64], tuple[int, int, int]]]:
    """Vehicle-local polygons (x forward, y right, in ground px) with RGB colours; the
    body colour is filled in by the caller (index 0)."""
    L, W = length, 0.62 * length

    def rect(x0: float, y0: float, x1: float, y1: float) -> NDArray[np.float64]:
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)

    wl, ww = 0.26 * L, 0.16 * L
    parts = [(rect(-L / 2, -W / 2, L / 2, W / 2), (0, 0, 0))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * 0.3 * L, sy * (W / 2 + ww / 2 - 0.06 * L)
            parts.append((rect(cx - wl / 2, cy - ww / 2, cx + wl / 2, cy + ww / 2), (18, 18, 18)))
    parts.append((rect(-0.18 * L, -0.2 * W, 0.16 * L, 0.2 * W), (200, 200, 190)))   # sensor deck
    parts.append((rect(0.3 * L, -0.12 * W, 0.45 * L, 0.12 * W), (230, 190, 40)))    # front light bar
    return parts


def _outline(length: float) -> NDArray[np.float64]:
    L, W = length, 0.62 * length
    return np.array([[-L / 2, -W / 2 - 0.1 * L], [L / 2, -W / 2 - 0.1 * L], [L / 2, W / 2 + 0.1 * L],
                     [-L / 2, W / 2 + 0.1 * L]], dtype=np.float64)


def _to_ground(local: NDArray[np.float64], xy: NDArray[np.float64], heading: float) -> NDArray[np.float64]:
    c, s = np.cos(heading), np.sin(heading)
    return np.column_stack([xy[0] + c * local[:, 0] - s * local[:, 1], xy[1] + s * local[:, 0] + c * local[:, 1]])


def _paste_ground(frame: NDArray[np.float32], layer: NDArray[np.float32], origin: NDArray[np.float64],
                  H_frame_from_photo: NDArray[np.float64], mode: str) -> None:
    """Blend a ground layer (h, w, 4 RGBA for ``over``; (h, w) strength for ``darken``)
    whose top-left sits at ``origin`` (photo px) into ``frame`` in place."""
    h, w = layer.shape[:2]
    T = np.array([[1, 0, origin[0]], [0, 1, origin[1]], [0, 0, 1.0]])
    M = compose(H_frame_from_photo, T)
    corners = apply_homography(M, np.array([[0, 0], [w, 0], [w, h], [0, h]], float))
    x0, y0 = np.floor(corners.min(0)).astype(int) - 1
    x1, y1 = np.ceil(corners.max(0)).astype(int) + 1
    H_img, W_img = frame.shape[:2]
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x1, W_img), min(y1, H_img)
    if xb <= xa or yb <= ya:
        return
    Mroi = compose(np.array([[1, 0, -xa], [0, 1, -ya], [0, 0, 1.0]]), M)
    warped = cv2.warpPerspective(layer, Mroi, (xb - xa, yb - ya), flags=cv2.INTER_LINEAR)
    roi = frame[ya:yb, xa:xb]
    if mode == "darken":
        roi *= (1.0 - warped)[..., None]
    else:
        a = warped[..., 3:4]
        roi[:] = roi * (1 - a) + warped[..., :3] * a


@dataclass(frozen=True)
class _Track:
    """The vehicle's drive on the ground: per-frame centre ``pos`` (N, 2) photo px and
    ``heading`` (N,) rad (x towards y), the frames it stands still, its length (photo px)."""

    pos: NDArray[np.float64]
    heading: NDArray[np.float64]
    stop: range
    length: float


_Layer = tuple[str, NDArray[np.float32], NDArray[np.float64]]
"""A ground layer: mode (``darken`` / ``over``), the layer (see :func:`_paste_ground`) and its
top-left on the photo (photo px)."""


def _zoom_and_roll(cfg: SimConfig, rng: np.random.Generator
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(scale, rot) per frame: photo px per frame px, easing from ``photo_px_per_px`` to
    ``zoom`` times it over the sequence (a half cosine), and the camera's roll (rad): a random
    start plus a sine of amplitude ``rotation_deg`` and a period of 0.7-1.3 sequences."""
    N = cfg.n_frames
    t = np.arange(N, dtype=np.float64)
    scale = cfg.photo_px_per_px * cfg.zoom ** (0.5 - 0.5 * np.cos(np.pi * t / max(N - 1, 1)))
    rot = np.deg2rad(rng.uniform(-180, 180)) + np.deg2rad(cfg.rotation_deg) * np.sin(
        2 * np.pi * t / rng.uniform(0.7 * N, 1.3 * N) + rng.uniform(0, 6))
    return scale, rot


def _drive(cfg: SimConfig, photo_wh: tuple[int, int], rng: np.random.Generator) -> _Track:
    """The vehicle: a curvy path on the ground at ``speed_px`` (+-30 %) per frame, with a stop
    of N/14 frames between 35 % and 50 % of the sequence (``stop_at``, ``stop_frames``), an
    optional 180-degree turn (``u_turn_at``), kept inside a safe rectangle (the
    camera's half diagonal from the photo's border; the middle 40 % of a photo too small for
    that) by steering back towards its middle whenever the point 6 lengths ahead leaves it."""
    N, W, Hh = cfg.n_frames, cfg.width, cfg.height
    pw, ph = photo_wh
    length_g = cfg.vehicle_px * cfg.photo_px_per_px
    speed_g = cfg.speed_px * cfg.photo_px_per_px
    half_diag = 0.5 * np.hypot(W, Hh) * cfg.photo_px_per_px
    lo = np.array([half_diag * 0.8, half_diag * 0.8])
    hi = np.array([pw, ph]) - lo
    if np.any(hi - lo < 8 * length_g):
        lo, hi = np.array([0.3 * pw, 0.3 * ph]), np.array([0.7 * pw, 0.7 * ph])
    xy = np.array([rng.uniform(lo[0] + 0.3 * (hi[0] - lo[0]), hi[0] - 0.3 * (hi[0] - lo[0])),
                   rng.uniform(lo[1] + 0.3 * (hi[1] - lo[1]), hi[1] - 0.3 * (hi[1] - lo[1]))])
    heading = rng.uniform(-np.pi, np.pi)
    stop0 = int(rng.integers(int(0.35 * N), max(int(0.5 * N), int(0.35 * N) + 1)))
    if cfg.stop_at is not None:
        stop0 = int(cfg.stop_at * N)
    stop = range(stop0, stop0 + (cfg.stop_frames if cfg.stop_frames is not None else max(N // 14, 1)))
    u_turn = range(0) if cfg.u_turn_at is None else range(int(cfg.u_turn_at * N),
                                                          int(cfg.u_turn_at * N) + cfg.u_turn_frames)
    w1, w2, p1, p2 = rng.uniform(0.02, 0.05), rng.uniform(0.06, 0.1), rng.uniform(0, 6), rng.uniform(0, 6)
    pos = np.zeros((N, 2))
    head = np.zeros(N)
    for i in range(N):
        pos[i], head[i] = xy, heading
        v = 0.0 if i in stop else speed_g * (1 + 0.3 * np.sin(0.05 * i + p1))
        turn = 0.045 * np.sin(w1 * i + p1) + 0.03 * np.sin(w2 * i + p2)
        if i in u_turn:
            turn = np.pi / len(u_turn)
        ahead = xy + 6 * length_g * np.array([np.cos(heading), np.sin(heading)])
        if i not in u_turn and (np.any(ahead < lo) or np.any(ahead > hi)):  # steer back towards the middle
            to_mid = np.arctan2(*(0.5 * (lo + hi) - xy)[::-1])
            turn += 0.08 * np.sign(np.sin(to_mid - heading))
        heading += turn
        xy = xy + v * np.array([np.cos(heading), np.sin(heading)])
    return _Track(pos, head, stop, length_g)


def _twin(track: _Track, cfg: SimConfig, meet: int) -> tuple[_Track, NDArray[np.bool_]]:
    """The look-alike's drive (``twin_mode``) and the frames it is in the scene.

    ``oncoming``: the same road driven backwards, ``twin_offset`` lengths to the side (the
    other lane): at frame i the twin is where the vehicle is at frame 2 meet - i, turned round
    (they pass at frame ``meet``; before and after, it is beyond the road). ``convoy``: where
    the vehicle was ``twin_lag`` frames before (from then on). ``parked``: standing
    ``twin_offset`` lengths beside where the vehicle is at frame ``meet``, all along."""
    n = len(track.pos)
    i = np.arange(n)
    offset = cfg.twin_offset
    if cfg.twin_mode == "oncoming":
        src, turn = 2 * meet - i, np.pi
    elif cfg.twin_mode == "convoy":
        src, turn, offset = i - cfg.twin_lag, 0.0, 0.0
    else:
        src, turn = np.full(n, meet), 0.0
    on = (src >= 0) & (src < n)
    src = np.clip(src, 0, n - 1)
    pos, head = track.pos[src], track.heading[src] + turn
    side = np.column_stack([-np.sin(head), np.cos(head)]) * offset * track.length
    return _Track(pos + side, head, range(0), track.length), on


def _camera(cfg: SimConfig, photo_wh: tuple[int, int], scale: NDArray[np.float64],
            rot: NDArray[np.float64], pos: NDArray[np.float64], rng: np.random.Generator
            ) -> NDArray[np.float64]:
    """(N, 3, 3) ``H_photo_from_frame``: the camera follows the vehicle with lag (12 % a
    frame), wanders (10 % of the frame size) and shakes (``jitter_px``, high-passed over 15
    frames), rolls by ``rot``, scales by ``scale``, tilts by ``tilt``; its centre is clipped
    so the whole frame stays on the photo (2-3 px inside)."""
    N, W, Hh = cfg.n_frames, cfg.width, cfg.height
    pw, ph = photo_wh
    t = np.arange(N, dtype=np.float64)
    lag = np.copy(pos)
    for i in range(1, N):
        lag[i] = lag[i - 1] + 0.12 * (pos[i] - lag[i - 1])
    amp = 0.1 * np.array([W, Hh]) * cfg.photo_px_per_px
    wander = amp * np.column_stack([np.sin(2 * np.pi * t / rng.uniform(1.0 * N, 1.6 * N) + rng.uniform(0, 6)),
                                    np.sin(2 * np.pi * t / rng.uniform(0.8 * N, 1.4 * N) + rng.uniform(0, 6))])
    shake = np.cumsum(rng.normal(0, cfg.jitter_px, (N, 2)), axis=0)
    shake = shake - np.array([np.convolve(shake[:, k], np.ones(15) / 15, "same") for k in range(2)]).T
    cam = lag + wander + shake * cfg.photo_px_per_px
    tilt = cfg.tilt * np.column_stack([np.sin(0.03 * t + rng.uniform(0, 6)), np.cos(0.025 * t + rng.uniform(0, 6))])
    Hs = np.zeros((N, 3, 3))
    C = np.array([[1, 0, -(W - 1) / 2], [0, 1, -(Hh - 1) / 2], [0, 0, 1.0]])
    for i in range(N):
        c, s = np.cos(rot[i]) * scale[i], np.sin(rot[i]) * scale[i]
        Hf = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.array([[1, 0, 0], [0, 1, 0],
                                                                         [tilt[i, 0], tilt[i, 1], 1.0]]) @ C
        corners = apply_homography(Hf, np.array([[0, 0], [W - 1, 0], [W - 1, Hh - 1], [0, Hh - 1]], float))
        lo_c, hi_c = -corners.min(0) + 2, np.array([pw, ph]) - corners.max(0) - 3
        centre = np.clip(cam[i], lo_c, np.maximum(lo_c, hi_c))
        Hs[i] = compose(np.array([[1, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1.0]]), Hf)
    return Hs


def _body_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    """The vehicle body's RGB: olive or rust, +-15 per channel."""
    body = np.array([60, 70, 55]) if rng.random() < 0.5 else np.array([150, 40, 30])
    body = np.clip(body + rng.integers(-15, 16, 3), 0, 255)
    return int(body[0]), int(body[1]), int(body[2])


def _ground_layers(cfg: SimConfig, photo: NDArray[np.uint8], track: _Track,
                   rng: np.random.Generator) -> tuple[list[_Layer], int | None]:
    """Ground layers on the path: a canopy shadow (darkening by 0.55, ``shadow_lengths``
    across) where the vehicle is at 15-30 % of the sequence, a tree crown (``crown_lengths``,
    the photo's grain tinted green) beside its path at 60-80 %, as enabled by ``shadow`` / ``occlusion``;
    and the frame the vehicle passes the crown (None: no crown)."""
    N = cfg.n_frames
    ph, pw = photo.shape[:2]
    length_g = track.length
    layers: list[_Layer] = []
    crown = None
    if cfg.shadow:
        k = int(rng.integers(int(0.15 * N), int(0.3 * N)))
        r = cfg.shadow_lengths * length_g
        poly = _blob(rng, r) + r * 1.4
        m = np.zeros((int(r * 2.8), int(r * 2.8)), np.float32)
        cv2.fillPoly(m, [np.round(poly).astype(np.int32)], 0.55)
        m = np.asarray(cv2.GaussianBlur(m, (0, 0), 0.12 * r), dtype=np.float32)
        layers.append(("darken", m, track.pos[k] - r * 1.4))
    if cfg.occlusion:
        k = crown = int(rng.integers(int(0.6 * N), int(0.8 * N)))
        r = cfg.crown_lengths * length_g
        side = np.array([-np.sin(track.heading[k]), np.cos(track.heading[k])]) * cfg.crown_side * length_g
        size = int(r * 3)
        ys, xs = rng.integers(0, ph - size), rng.integers(0, pw - size)
        tex = photo[ys:ys + size, xs:xs + size].astype(np.float32)
        tex = 0.5 * tex + 0.5 * np.array([40, 90, 35], np.float32)  # a green crown with the photo's grain
        alpha = np.zeros((size, size), np.float32)
        cv2.fillPoly(alpha, [np.round(_blob(rng, r) + size / 2).astype(np.int32)], 1.0)
        alpha = np.asarray(cv2.GaussianBlur(alpha, (0, 0), 0.08 * r), dtype=np.float32)
        layers.append(("over", np.dstack([tex, alpha]), track.pos[k] + side - size / 2))
    return layers, crown


def _draw_vehicle(frame: NDArray[np.float32],
                  polys: list[tuple[NDArray[np.float64], tuple[int, int, int]]],
                  rng: np.random.Generator, ss: int = 4
                  ) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
    """Draw the vehicle's frame-px polygons into ``frame`` in place, supersampled ``ss`` times
    with a grain of 6 grey levels (drawn from ``rng`` only when some of it is in the frame);
    returns its true box ``x0, y0, x1, y1`` (frame px, may leave the frame) and its (H, W)
    coverage in the frame."""
    Hh, W = frame.shape[:2]
    allpts = np.vstack([p for p, _ in polys])
    box = np.array([*allpts.min(0), *allpts.max(0)])
    x0, y0 = np.floor(allpts.min(0)).astype(int) - 2
    x1, y1 = np.ceil(allpts.max(0)).astype(int) + 3
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x1, W), min(y1, Hh)
    vmask_full = np.zeros((Hh, W), np.float32)
    if xb > xa and yb > ya:
        pw_, ph_ = (xb - xa) * ss, (yb - ya) * ss
        spr = np.zeros((ph_, pw_, 3), np.float32)
        alpha = np.zeros((ph_, pw_), np.float32)
        for p, col in polys:
            q = np.round((p - [xa - 0.5 + 0.5 / ss, ya - 0.5 + 0.5 / ss]) * ss * 16).astype(np.int32)
            cv2.fillPoly(spr, [q], tuple(float(v) for v in col), lineType=cv2.LINE_8, shift=4)
            cv2.fillPoly(alpha, [q], 1.0, lineType=cv2.LINE_8, shift=4)
        texture = rng.normal(0, 6, spr.shape[:2])[..., None].astype(np.float32)
        spr = cv2.resize(spr + texture * alpha[..., None], (xb - xa, yb - ya), interpolation=cv2.INTER_AREA)
        alpha = np.asarray(cv2.resize(alpha, (xb - xa, yb - ya), interpolation=cv2.INTER_AREA), np.float32)
        roi = frame[ya:yb, xa:xb]
        roi[:] = roi * (1 - alpha[..., None]) + spr * alpha[..., None]
        vmask_full[ya:yb, xa:xb] = alpha
    return box, vmask_full


def _apply_layers(frame: NDArray[np.float32], layers: list[_Layer], vmask: NDArray[np.float32],
                  H_frame_from_photo: NDArray[np.float64]) -> tuple[float, float]:
    """Paste the ground layers into ``frame`` in place; returns (shadowed, occluded): the
    share of the vehicle's coverage ``vmask`` under the shadow (relative to its full 0.55
    darkening, at most 1) and under the crown (0 when the vehicle is out of the frame)."""
    shad = occl = 0.0
    vis_before = float(vmask.sum())
    for mode, layer, origin in layers:
        if mode == "darken":
            probe = vmask.copy()[..., None].repeat(3, 2)
            _paste_ground(probe, layer, origin, H_frame_from_photo, "darken")
            shad = 1 - float(probe[..., 0].sum()) / max(vis_before, 1e-6) if vis_before else 0.0
            shad = min(1.0, shad / 0.55)
            _paste_ground(frame, layer, origin, H_frame_from_photo, "darken")
        else:
            probe = np.dstack([vmask] * 3)
            covered = np.dstack([layer[..., 3:4].repeat(3, 2), layer[..., 3]])
            cover = np.zeros_like(probe)
            _paste_ground(cover, covered, origin, H_frame_from_photo, "over")
            occl = float((cover[..., 0] * vmask).sum()) / max(vis_before, 1e-6) if vis_before else 0.0
            _paste_ground(frame, layer, origin, H_frame_from_photo, "over")
    return shad, occl


_SUN = np.array([0.3, 0.12])
"""Where the vehicles' shadows fall, in vehicle lengths on the ground (``own_shadow``)."""


def _cast_shadow(frame: NDArray[np.float32], poly_px: NDArray[np.float64]) -> None:
    """Darken ``frame`` in place by 0.45 inside ``poly_px`` (frame px), with a soft edge."""
    Hh, W = frame.shape[:2]
    x0, y0 = np.maximum(np.floor(poly_px.min(0)).astype(int) - 3, 0)
    x1, y1 = np.minimum(np.ceil(poly_px.max(0)).astype(int) + 4, [W, Hh])
    if x1 <= x0 or y1 <= y0:
        return
    m = np.zeros((y1 - y0, x1 - x0), np.float32)
    cv2.fillPoly(m, [np.round((poly_px - [x0, y0]) * 16).astype(np.int32)], 0.45, lineType=cv2.LINE_AA, shift=4)
    m = np.asarray(cv2.GaussianBlur(m, (0, 0), 0.8), dtype=np.float32)
    frame[y0:y1, x0:x1] *= (1 - m)[..., None]


def _motion_blur(frame: NDArray[np.float32], d: NDArray[np.float64]) -> NDArray[np.float32] | None:
    """``frame`` smeared along the image motion ``d`` (photo px at the frame's scale, since
    the previous frame) over 60 % of the frame interval; None when that is under 1.5 px."""
    n = float(np.linalg.norm(d)) * 0.6  # exposure: 60 % of the frame interval
    if n < 1.5:
        return None
    ksz = int(np.ceil(n)) | 1
    kern = np.zeros((ksz, ksz), np.float32)
    u = d / max(float(np.linalg.norm(d)), 1e-9)
    c0 = (ksz - 1) / 2
    cv2.line(kern, (int(round(c0 - u[0] * n / 2)), int(round(c0 - u[1] * n / 2))),
             (int(round(c0 + u[0] * n / 2)), int(round(c0 + u[1] * n / 2))), 1.0, 1)
    kern /= kern.sum()
    return np.asarray(cv2.filter2D(frame, -1, kern), dtype=np.float32)


def _finish_frame(frame: NDArray[np.float32], i: int, cfg: SimConfig, rng: np.random.Generator) -> bytes:
    """Exposure flicker (3 % sine plus 1 % noise), sensor noise (``noise`` grey levels) and
    JPEG compression (``jpeg_quality``) of frame ``i``."""
    frame *= float(1 + 0.03 * np.sin(0.21 * i) + rng.normal(0, 0.01))
    frame += np.asarray(rng.normal(0, cfg.noise, frame.shape), dtype=np.float32)
    out = np.clip(frame, 0, 255).astype(np.uint8)
    _ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    return bytes(buf.tobytes())


def render_sequence(photo: NDArray[np.uint8], config: SimConfig | None = None) -> SimSequence:
    """Render a sequence over ``photo`` ((H, W, 3) RGB uint8, the ground); see the module docstring.

    Phases, all drawing from one generator in this order: the camera's zoom and roll
    (:func:`_zoom_and_roll`), the vehicle's drive (:func:`_drive`), the camera path
    (:func:`_camera`), the body colour, the ground layers (:func:`_ground_layers`); then
    per frame: warp the photo, draw the vehicle, paste the layers, motion blur, flicker,
    noise and JPEG.
    """
    cfg = config or SimConfig()
    rng = np.random.default_rng(cfg.seed)
    ph, pw = photo.shape[:2]
    N, W, Hh = cfg.n_frames, cfg.width, cfg.height
    scale, rot = _zoom_and_roll(cfg, rng)
    track = _drive(cfg, (pw, ph), rng)
    Hs = _camera(cfg, (pw, ph), scale, rot, track.pos, rng)
    events: dict[str, list[int]] = {}
    body = _body_colour(rng)
    layers, crown = _ground_layers(cfg, photo, track, rng)
    parts = _vehicle_parts(track.length)
    parts[0] = (parts[0][0], body)
    meet = crown if cfg.twin_meets == "crown" and crown is not None else (N - 1) // 2
    twin, twin_on = _twin(track, cfg, meet) if cfg.twin else (None, np.zeros(N, bool))
    twin_rng = np.random.default_rng([cfg.seed, 1])  # its own stream: the rest is drawn as without it
    twin_boxes = np.full((N, 4), np.nan) if twin is not None else None
    jpeg: list[bytes] = []
    boxes = np.zeros((N, 4))
    occl = np.zeros(N)
    shad = np.zeros(N)
    prev_centre = None
    for i in range(N):
        Hf = Hs[i]
        Hinv = invert(Hf)
        frame = cv2.warpPerspective(photo, Hf, (W, Hh), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REFLECT).astype(np.float32)
        polys = [(apply_homography(Hinv, _to_ground(p, track.pos[i], track.heading[i])), col)
                 for p, col in parts]
        if cfg.own_shadow:
            for t, here in ((track, True), (twin, twin is not None and twin_on[i])):
                if t is not None and here:
                    _cast_shadow(frame, apply_homography(Hinv, _to_ground(
                        _outline(t.length), t.pos[i] + _SUN * t.length, t.heading[i])))
        if twin is not None and twin_boxes is not None and twin_on[i]:
            twin_polys = [(apply_homography(Hinv, _to_ground(p, twin.pos[i], twin.heading[i])), col)
                          for p, col in parts]
            twin_boxes[i], _ = _draw_vehicle(frame, twin_polys, twin_rng)
        boxes[i], vmask = _draw_vehicle(frame, polys, rng)
        shad[i], occl[i] = _apply_layers(frame, layers, vmask, Hinv)
        if cfg.blur:
            centre = apply_homography(Hf, np.array([[(W - 1) / 2, (Hh - 1) / 2]]))[0] / scale[i]
            if prev_centre is not None:
                blurred = _motion_blur(frame, centre - prev_centre)
                if blurred is not None:
                    frame = blurred
                    events.setdefault("blur", []).append(i)
            prev_centre = centre
        jpeg.append(_finish_frame(frame, i, cfg, rng))
    events["stop"] = list(track.stop)
    events["shadow"] = [int(i) for i in np.flatnonzero(shad > 0.3)]
    events["occluded"] = [int(i) for i in np.flatnonzero(occl > 0.2)]
    if twin_boxes is not None:
        gap = np.linalg.norm((twin_boxes[:, :2] + twin_boxes[:, 2:]) / 2 - (boxes[:, :2] + boxes[:, 2:]) / 2, axis=1)
        events["twin_near"] = [int(i) for i in np.flatnonzero(gap < 4 * (boxes[:, 2] - boxes[:, 0]).clip(1))]
    return SimSequence([f"f{i:04d}" for i in range(N)], jpeg, boxes, Hs, occl, shad, cfg, events, twin_boxes)
