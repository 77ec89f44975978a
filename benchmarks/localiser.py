"""Benchmark: the UGV localiser (``--ugv track``) vs OpenCV trackers and a tracking-by-detection
baseline, on the same frames, in one run.

Sequences: :func:`synthetic.ugv_sim.render_sequence` over real nadir photos in
``../shared/realdata`` (read in place, never copied): a camera moving over the photo
(translation following the vehicle, rotation, zoom, slight tilt, shake), a code-drawn
vehicle that drives a curvy path with a stop, grows with the zoom, passes a canopy shadow
and under a tree crown, with motion blur, noise and JPEG; 1280x720 at 10 fps. Each
:data:`SCENARIOS` row adds one situation of the issue (see its ``what``):

* sizes: seeds of about 8, 40, 150 and 300 px;
* identity: a look-alike driving the other way that passes while the vehicle is under the
  crown, one following in the same lane, one parked beside the road; the vehicle's own shadow;
* long runs (800 frames): a 180-degree turn, sun to shade for good, 6x growth as the camera
  descends, half under the crown, a 20 s stop.

Every scenario has development seeds (looked at while developing the localiser,
``--dev``) and one reported seed that was not.

Methods, all seeded with the same true box in frame 0:

* ``track`` (ours): :func:`registration.ugv_tracker.track_ugv` on the toolkit's own
  registration of the rendered frames (:func:`registration.chain.register_sequence`,
  consecutive homographies), with the physics gate of a user who knows the GSD and the
  UGV's top speed -- the headline;
* ``track (true H)``: the same on the true homographies (ablation: registration error);
* ``track (point seed)``: ours seeded with the box centre only (the box is estimated);
* the peers: OpenCV ``CSRT``, ``KCF``, ``MIL`` on the raw frames, and ``tracking by
  detection`` (:func:`tracking_by_detection`): motion-compensated background subtraction on
  the same registration, blobs of the vehicle's size, nearest to a constant-velocity
  prediction. When a peer reports failure its last position is kept (in its favour) and
  the frame counts as not ok.

Per sequence, the registration's error on each usable consecutive pair against the true
homography (``registration.corner_error_px``: the mean distance of the four mapped frame
corners). Per method and sequence: share of frames whose position lies inside the true box (the
frames after the seed with the vehicle's centre in view; the simulated camera does not always
keep up), median centre error (px), share of frames reported ok, the share
of *ok* frames whose position is off the vehicle (outside the true box), and the largest
ground speed implied between consecutive ok frames (true geometry) against the limit.

Run: ``.venv/bin/python benchmarks/localiser.py [--quick] [--dev] [--only NAME]``; writes
``benchmarks/results/localiser.json`` and ``.md`` (``--dev``: ``localiser_dev.*``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from registration.chain import register_sequence  # noqa: E402
from registration.config import SequenceConfig  # noqa: E402
from registration.geometry import compose, corner_error_px, invert  # noqa: E402
from registration.localise import UgvObservation  # noqa: E402
from registration.ugv_physics import GroundScale, UgvPhysics  # noqa: E402
from registration.ugv_tracker import UgvSeed, UgvTrackerConfig, available_appearance, track_ugv  # noqa: E402
from scenes.coords import apply_homography  # noqa: E402
from scenes.images import read_rgb  # noqa: E402
from scenes.io import write_json  # noqa: E402
from synthetic.ugv_sim import SimConfig, SimSequence, render_sequence  # noqa: E402

REAL = ROOT.parent / "shared" / "realdata"
FPS = 10.0
OUT = ROOT / "benchmarks" / "results"
PHOTOS = {
    "brighton": REAL / "drone_dataset_brighton_beach" / "images" / "DJI_0025.JPG",
    "seneca": REAL / "odm_data_seneca" / "images" / "IMG_0503.jpg",
}
VEHICLE_M = 1.0
"""The simulated UGV's length (m): the ground scale a user would give in ``flight.json``."""


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One benchmark sequence: a photo, the simulator's settings, the seeds.

    ``dev_seeds`` were looked at while developing the localiser; ``seed`` is reported."""

    name: str
    what: str
    photo: str
    sim: dict[str, Any]
    seed: int
    dev_seeds: tuple[int, ...] = (0, 1, 2)

    def config(self, seed: int) -> SimConfig:
        return SimConfig(seed=seed, **self.sim)

    def top_speed_mps(self) -> float:
        """The UGV's top speed (m/s) as its user would configure it: the drive's fastest
        (``speed_px`` +30 %) with 10 % to spare, rounded up to 0.5 m/s."""
        c = self.config(0)
        v = c.speed_px * 1.3 * FPS * VEHICLE_M / c.vehicle_px
        return float(np.ceil(1.1 * v * 2) / 2)


#: the benchmark's sequences; 1280x720 at 10 fps everywhere
SCENARIOS = (
    Scenario("8 px", "an 8 px vehicle: canopy shadow, crown, stop, 2x growth", "brighton",
             {"vehicle_px": 8.0, "n_frames": 200}, seed=108),
    Scenario("40 px, oncoming look-alike", "a 40 px vehicle; a look-alike drives the other way, 1.2 lengths "
             "beside it, and passes as it is under the crown", "seneca",
             {"vehicle_px": 40.0, "photo_px_per_px": 0.5, "speed_px": 8.8, "twin": True, "twin_meets": "crown",
              "twin_offset": 1.2, "n_frames": 200}, seed=140),
    Scenario("150 px, own shadow", "a 150 px vehicle close up, casting its own shadow, 1.25x growth",
             "brighton", {"vehicle_px": 150.0, "photo_px_per_px": 0.25, "speed_px": 18.0, "zoom": 0.8,
                          "own_shadow": True, "jitter_px": 3.0, "n_frames": 200}, seed=150),
    Scenario("300 px, half under the crown", "a 300 px vehicle close up, half under a crown", "seneca",
             {"vehicle_px": 300.0, "photo_px_per_px": 0.15, "speed_px": 18.0, "zoom": 1.0, "crown_lengths": 0.6,
              "crown_side": 0.5, "jitter_px": 4.0, "n_frames": 200}, seed=130),
    Scenario("convoy look-alike", "a 12 px vehicle followed in the same lane by a look-alike 30 frames "
             "(about 6 lengths) behind, closing to 2 lengths while it stops", "brighton",
             {"vehicle_px": 12.0, "twin": True, "twin_mode": "convoy", "twin_lag": 30, "n_frames": 300}, seed=112),
    Scenario("parked look-alike, own shadow", "a 12 px vehicle casting its shadow passes a parked "
             "look-alike 1.5 lengths beside the road", "seneca",
             {"vehicle_px": 12.0, "twin": True, "twin_mode": "parked", "twin_offset": 1.5, "own_shadow": True,
              "n_frames": 300}, seed=113),
    Scenario("long run (Brighton)", "800 frames: a 180-degree turn, sun to shade for good, 6x growth as "
             "the camera descends, half under the crown, a 20 s stop", "brighton",
             {"vehicle_px": 8.0, "photo_px_per_px": 2.0, "zoom": 1 / 6, "u_turn_at": 0.15, "stop_at": 0.45,
              "stop_frames": 200, "shadow_lengths": 12.0, "crown_lengths": 1.0, "crown_side": 0.9,
              "n_frames": 800}, seed=180),
    Scenario("long run (Seneca)", "the same over the Seneca farmstead, 1000 frames", "seneca",
             {"vehicle_px": 8.0, "photo_px_per_px": 2.0, "zoom": 1 / 6, "u_turn_at": 0.6, "stop_at": 0.3,
              "stop_frames": 200, "shadow_lengths": 12.0, "crown_lengths": 1.0, "crown_side": 0.9,
              "n_frames": 1000}, seed=181),
)


def physics_of(sc: Scenario, seq: SimSequence) -> tuple[UgvPhysics, UgvTrackerConfig]:
    """The physics gate as a user who knows the GSD and the UGV's top speed sets it up: the
    seed frame's GSD (the vehicle is ``VEHICLE_M`` long) and the scenario's top speed."""
    gsd = VEHICLE_M / seq.config.vehicle_px
    times = {f: i / FPS for i, f in enumerate(seq.frame_ids)}
    return (UgvPhysics(GroundScale(gsd, "the simulator's truth"), times),
            UgvTrackerConfig(max_speed_mps=sc.top_speed_mps()))


def implied_speeds(seq: SimSequence, xy: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.float64]:
    """(M,) ground speed (m/s) between consecutive ok frames, from their positions mapped onto
    the ground (the photo) by the true cameras."""
    m_per_photo_px = VEHICLE_M / (seq.config.vehicle_px * seq.config.photo_px_per_px)
    idx = [i for i in range(len(ok)) if ok[i] and np.all(np.isfinite(xy[i]))]
    g = np.array([apply_homography(seq.H_photo_from_frame[i], xy[i][None])[0] for i in idx]).reshape(-1, 2)
    if len(idx) < 2:
        return np.zeros(0)
    return np.asarray(np.linalg.norm(np.diff(g, axis=0), axis=1) * m_per_photo_px / (np.diff(idx) / FPS))


def score(seq: SimSequence, xy: np.ndarray, ok: np.ndarray) -> dict[str, Any]:
    """Metrics over frames 1..N-1 (frame 0 is the seed). ``xy`` (N, 2), NaN = no position."""
    b, c = seq.boxes_px[1:], seq.centres_px[1:]
    p, k = xy[1:], ok[1:]
    have = np.all(np.isfinite(p), axis=1)
    inside = have & (p[:, 0] >= b[:, 0]) & (p[:, 0] <= b[:, 2]) & (p[:, 1] >= b[:, 1]) & (p[:, 1] <= b[:, 3])
    err = np.where(have, np.linalg.norm(np.where(have[:, None], p, 0) - c, axis=1), np.inf)
    # the frames whose vehicle centre is in the frame (the camera does not always keep up): the
    # shares of frames are over these; an ok frame while the vehicle is out of view is off it
    view = (c[:, 0] >= 0) & (c[:, 0] < seq.config.width) & (c[:, 1] >= 0) & (c[:, 1] < seq.config.height)
    n_ok = int(k.sum())
    occl = (seq.occluded[1:] > 0.2) & view
    speeds = implied_speeds(seq, xy, ok)
    return {"frames": int(view.sum()), "frames_out_of_view": int((~view).sum()),
            "inside_box": float(inside[view].mean()), "median_centre_error_px": float(np.median(err[view])),
            "ok_share": float(k[view].mean()), "ok_off_vehicle": float((k & ~inside).sum() / max(n_ok, 1)),
            "ok_off_vehicle_frames": int((k & ~inside).sum()),
            "inside_box_when_occluded": float(inside[occl].mean()) if occl.any() else None,
            "ok_when_occluded": float(k[occl].mean()) if occl.any() else None,
            "largest_implied_speed_mps": round(float(speeds.max()), 2) if speeds.size else None}


def run_opencv(seq: SimSequence, name: str) -> tuple[np.ndarray, np.ndarray]:
    make: Callable[[], Any] = {"CSRT": getattr(cv2, "TrackerCSRT_create", None),
                               "KCF": getattr(cv2, "TrackerKCF_create", None), "MIL": cv2.TrackerMIL_create}[name]
    x0, y0, x1, y1 = seq.boxes_px[0]
    tr = make()
    tr.init(cv2.cvtColor(seq.load(seq.frame_ids[0]), cv2.COLOR_RGB2BGR),
            (int(round(x0)), int(round(y0)), max(int(round(x1 - x0)), 2), max(int(round(y1 - y0)), 2)))
    n = len(seq.frame_ids)
    xy, ok = np.full((n, 2), np.nan), np.zeros(n, bool)
    xy[0], ok[0] = [(x0 + x1) / 2, (y0 + y1) / 2], True
    for i in range(1, n):
        good, box = tr.update(cv2.cvtColor(seq.load(seq.frame_ids[i]), cv2.COLOR_RGB2BGR))
        if good:
            bx, by, bw, bh = box
            xy[i], ok[i] = [bx + (bw - 1) / 2, by + (bh - 1) / 2], True
        else:
            xy[i] = xy[i - 1]
    return xy, ok


def tracking_by_detection(seq: SimSequence, step: Callable[[str, str], NDArray[np.float64] | None],
                          lags: tuple[int, ...] = (3, 6, 9)) -> tuple[np.ndarray, np.ndarray]:
    """The peer a practitioner would build from OpenCV: motion-compensated background
    subtraction and nearest-neighbour association.

    Each frame's background is the per-pixel median of the frames ``lags`` before, warped onto
    it by the chained registration ``step`` (``H_prev_from_next``); detections are the
    connected components of the difference (above 4 robust sigmas and 15 grey levels) of
    0.3-4x the vehicle's area (tracked through the registration's scale); the track takes the
    detection nearest to its constant-velocity prediction within 1.5 vehicle sizes (ok) and
    otherwise coasts (not ok). Runs at half resolution for vehicles over 60 px."""
    ids = seq.frame_ids
    n = len(ids)
    x0, y0, x1, y1 = seq.boxes_px[0]
    f = 0.5 if max(x1 - x0, y1 - y0) > 60 else 1.0
    S = np.diag([f, f, 1.0])
    pos, vel = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) * f, np.zeros(2)
    size, area = max(x1 - x0, y1 - y0) * f, (x1 - x0) * (y1 - y0) * f * f * 0.5
    xy, ok = np.full((n, 2), np.nan), np.zeros(n, bool)
    xy[0], ok[0] = pos / f, True
    frames: list[NDArray[np.uint8]] = []
    H_cur_from_k: list[NDArray[np.float64]] = []  # frame k -> current (scaled px), for the kept frames
    lost = 0
    for i, fid in enumerate(ids):
        img = cv2.cvtColor(seq.load(fid), cv2.COLOR_RGB2GRAY)
        if f != 1.0:
            img = cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        if i > 0:
            H = step(ids[i - 1], fid)
            if H is None:
                xy[i:] = xy[i - 1]
                break
            Hs = compose(S, compose(invert(H), invert(S)))  # previous -> current (scaled px)
            H_cur_from_k = [compose(Hs, M) for M in H_cur_from_k]
            moved = apply_homography(Hs, np.array([pos, pos + vel]))
            pos, vel = moved[0], moved[1] - moved[0]
            s = float(np.sqrt(abs(np.linalg.det(Hs[:2, :2]))))
            size, area = size * s, area * s * s
            pred = pos + vel
            found = None
            back = [k for k in lags if k <= len(frames)]
            if len(back) >= 2:
                stack = [cv2.warpPerspective(frames[-k], H_cur_from_k[-k], img.shape[::-1]) for k in back]
                valid = np.min([cv2.warpPerspective(np.full_like(img, 255), H_cur_from_k[-k], img.shape[::-1])
                                for k in back], axis=0) > 0
                diff = cv2.absdiff(img, np.median(np.stack(stack), axis=0).astype(np.uint8))
                vals = diff[valid]
                thr = max(4 * 1.4826 * float(np.median(np.abs(vals - np.median(vals)))), 15.0) if vals.size else 255
                mask = ((diff > thr) & valid).astype(np.uint8)
                mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
                nlab, _lab, stats, cents = cv2.connectedComponentsWithStats(mask)
                gate = 1.5 * size + 2.0 * lost
                best = np.inf
                for j in range(1, nlab):
                    if not 0.3 * area <= stats[j, cv2.CC_STAT_AREA] <= 4 * area:
                        continue
                    d = float(np.linalg.norm(cents[j] - pred))
                    if d < gate and d < best:
                        best, found = d, cents[j]
            if found is not None:
                vel = 0.6 * vel + 0.4 * (found - pos) if lost == 0 else (found - pos) / (lost + 1)
                pos, lost, ok[i] = np.asarray(found, float), 0, True
            else:
                pos, lost = pred, lost + 1
            xy[i] = pos / f
        frames.append(img)
        H_cur_from_k.append(np.eye(3))
        if len(frames) > max(lags):
            frames.pop(0)
            H_cur_from_k.pop(0)
    return xy, ok


def as_arrays(seq: SimSequence, obs: dict[str, UgvObservation]) -> tuple[np.ndarray, np.ndarray]:
    n = len(seq.frame_ids)
    xy, ok = np.full((n, 2), np.nan), np.zeros(n, bool)
    for i, f in enumerate(seq.frame_ids):
        o = obs[f]
        if o.xy_px is not None:
            xy[i] = o.xy_px
        ok[i] = o.ok
    return xy, ok


def register(seq: SimSequence) -> tuple[Callable[[str, str], NDArray[np.float64] | None], dict[str, Any]]:
    """The toolkit's own registration of the frames: ``(prev, next) -> H_prev_from_next``."""
    t0 = time.perf_counter()
    reg = register_sequence(seq.frame_ids, seq.load, config=SequenceConfig(keyframes=False, cycle_checks=False,
                                                                         auto_motion_model=False))
    cons = reg.consecutive()
    H_reg = {(lk.ref, lk.cur): lk.result.H_ref_from_cur for lk in cons if lk.result.usable}
    # each usable pair's error against the true homography: the toolkit's corner error (the
    # mean distance of the four mapped frame corners, frame px)
    w, h = seq.config.width, seq.config.height
    errs = np.array([corner_error_px(H, seq.true_H(a, b), w, h) for (a, b), H in H_reg.items()])
    info = {"register_s": round(time.perf_counter() - t0, 1), "registration_pairs": len(cons),
            "registration_ok_pairs": len(H_reg),
            "registration_error_px_median_p90_max": [round(float(np.percentile(errs, q)), 2) for q in (50, 90, 100)]
            if errs.size else None,
            "registration_pairs_over_2px": int((errs > 2).sum())}
    return (lambda a, b: H_reg.get((a, b))), info


def one_sequence(sc: Scenario, seed: int, methods: str = "all") -> dict[str, Any]:
    """Render ``sc`` with ``seed`` and run every method (``methods="ours"``: ours on the true
    homographies only, the quick development loop)."""
    t0 = time.perf_counter()
    seq = render_sequence(read_rgb(PHOTOS[sc.photo]), sc.config(seed))
    ids = seq.frame_ids
    w = seq.boxes_px[:, 2] - seq.boxes_px[:, 0]
    out: dict[str, Any] = {"scenario": sc.name, "what": sc.what, "photo": sc.photo, "seed": seed,
                           "frames": len(ids), "render_s": round(time.perf_counter() - t0, 1),
                           "vehicle_box_px_first_last": [round(float(w[0]), 1), round(float(w[-1]), 1)],
                           "events": {k: len(v) for k, v in seq.events.items()},
                           "top_speed_mps": sc.top_speed_mps(), "methods": {}}
    physics, cfg = physics_of(sc, seq)
    x0, y0, x1, y1 = seq.boxes_px[0]
    box_seed = UgvSeed.from_box(ids[0], x0, y0, x1, y1)
    runs: dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]] = {
        "track (true H)": lambda: as_arrays(seq, track_ugv(ids, seq.load, seq.true_H, box_seed, cfg,
                                                           physics=physics))}
    if methods == "all":
        step, info = register(seq)
        out.update(info)
        runs = {"track": lambda: as_arrays(seq, track_ugv(ids, seq.load, step, box_seed, cfg, physics=physics)),
                **runs,
                "track (point seed)": lambda: as_arrays(seq, track_ugv(ids, seq.load, step,
                                                                       UgvSeed(ids[0], box_seed.xy_px), cfg,
                                                                       physics=physics)),
                "tracking by detection": lambda: tracking_by_detection(seq, step)}
        for name in ("CSRT", "KCF", "MIL"):
            if name == "MIL" or name.lower() in available_appearance():
                runs[f"opencv {name}"] = lambda name=name: run_opencv(seq, name)  # type: ignore[misc]
    for name, fn in runs.items():
        t0 = time.perf_counter()
        xy, ok = fn()
        out["methods"][name] = {**score(seq, xy, ok), "time_s": round(time.perf_counter() - t0, 1)}
    return out


def pooled(seqs: list[dict[str, Any]]) -> dict[str, Any]:
    """Frame-weighted means over the sequences, per method (those every sequence ran)."""
    out: dict[str, Any] = {}
    for m in [m for m in seqs[0]["methods"] if all(m in s["methods"] for s in seqs)]:
        rows = [s["methods"][m] for s in seqs]
        n = np.array([r["frames"] for r in rows], float)
        n_ok = np.array([r["ok_share"] * r["frames"] for r in rows])
        out[m] = {"inside_box": float((np.array([r["inside_box"] for r in rows]) * n).sum() / n.sum()),
                  "median_of_median_centre_error_px": float(np.median([r["median_centre_error_px"] for r in rows])),
                  "ok_share": float(n_ok.sum() / n.sum()),
                  "ok_off_vehicle": float(sum(r["ok_off_vehicle_frames"] for r in rows) / max(n_ok.sum(), 1)),
                  "worst_sequence_inside_box": float(min(r["inside_box"] for r in rows))}
    return out


def markdown(res: dict[str, Any]) -> str:
    pool = res["pooled"]
    lines = ["# UGV localiser benchmark", "",
             f"{len(res['sequences'])} sequences of 1280x720 at {FPS:g} fps over real photos "
             f"({'development' if res['dev'] else 'reported'} seeds); every method seeded with the same true box "
             "in frame 0. `track` is ours on the toolkit's own registration of the frames (the headline); "
             "`track (true H)` the ablation with the true homographies.", "",
             "Done-when (reported seeds): inside the true box >= 95 % of all frames, <= 0.5 % of ok frames off "
             "the vehicle, the worst sequence >= 85 % inside, >= 1.5x the best peer's inside share.", ""]
    peers = [m for m in pool if not m.startswith("track")]
    if "track" in pool and peers:
        best = max(peers, key=lambda m: pool[m]["inside_box"])
        lines += [f"Ours {100 * pool['track']['inside_box']:.1f} % inside vs the best peer ({best}) "
                  f"{100 * pool[best]['inside_box']:.1f} %: "
                  f"{pool['track']['inside_box'] / max(pool[best]['inside_box'], 1e-9):.2f}x.", ""]
    lines += ["## Pooled over all sequences", "",
              "| method | inside true box | median centre error (px, median over seqs) | frames ok | ok but off the "
              "vehicle | worst sequence inside |", "| --- | --- | --- | --- | --- | --- |"]
    for m, r in pool.items():
        lines.append(f"| {m} | {100 * r['inside_box']:.1f} % | {r['median_of_median_centre_error_px']:.1f} | "
                     f"{100 * r['ok_share']:.1f} % | {100 * r['ok_off_vehicle']:.2f} % | "
                     f"{100 * r['worst_sequence_inside_box']:.1f} % |")
    for s in res["sequences"]:
        ev = s["events"]
        lines += ["", f"## {s['scenario']} ({s['photo']}, seed {s['seed']})", "",
                  f"{s['what']}. {s['frames']} frames; vehicle box {s['vehicle_box_px_first_last'][0]} -> "
                  f"{s['vehicle_box_px_first_last'][1]} px wide; {ev.get('shadow', 0)} frames in the canopy shadow, "
                  f"{ev.get('occluded', 0)} more than 20 % under the crown, {ev.get('stop', 0)} stopped"
                  + (f", {ev['twin_near']} with the look-alike within 4 lengths" if "twin_near" in ev else "")
                  + f"; top speed {s['top_speed_mps']:g} m/s"
                  + (f"; registration {s['registration_ok_pairs']}/{s['registration_pairs']} pairs usable "
                     f"({s['register_s']} s)" if "register_s" in s else "")
                  + (f", their error against the true homographies {e[0]:g} px median, {e[1]:g} px P90, {e[2]:g} px "
                     f"at most, {s['registration_pairs_over_2px']} pairs over 2 px"
                     if (e := s.get("registration_error_px_median_p90_max")) else "") + ".", "",
                  "| method | inside true box | median centre error (px) | frames ok | ok but off the vehicle | "
                  "inside when occluded | largest implied speed (m/s) | time (s) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for m, r in s["methods"].items():
            occ_in = "-" if r["inside_box_when_occluded"] is None else f"{100 * r['inside_box_when_occluded']:.0f} %"
            v = "-" if r["largest_implied_speed_mps"] is None else f"{r['largest_implied_speed_mps']:g}"
            lines.append(f"| {m} | {100 * r['inside_box']:.1f} % | {r['median_centre_error_px']:.1f} | "
                         f"{100 * r['ok_share']:.1f} % | {100 * r['ok_off_vehicle']:.2f} % "
                         f"({r['ok_off_vehicle_frames']}) | {occ_in} | {v} | {r['time_s']} |")
    return "\n".join(lines) + "\n"


def _one(task: tuple[Scenario, int, str]) -> dict[str, Any]:
    """One sequence, kept in ``results/localiser_seqs/`` so that a rerun (after a crash or a
    kill) does only the rest; ``--fresh`` clears them."""
    sc, seed, methods = task
    done = OUT / "localiser_seqs" / f"{sc.name.replace(' ', '_').replace(',', '')}_{seed}_{methods}.json"
    if done.is_file():
        return dict(json.loads(done.read_text(encoding="utf-8")))
    cv2.setNumThreads(1)
    r = one_sequence(sc, seed, methods)
    write_json(done, r)
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="ours on the true homographies only")
    ap.add_argument("--dev", action="store_true", help="the development seeds instead of the reported ones")
    ap.add_argument("--only", default="", help="comma-separated scenario names (prefixes) to run")
    ap.add_argument("--jobs", type=int, default=1, help="sequences run in parallel (processes)")
    ap.add_argument("--fresh", action="store_true", help="forget the sequences a previous run finished")
    args = ap.parse_args()
    if args.fresh:
        for f in (OUT / "localiser_seqs").glob("*.json"):
            f.unlink()
    (OUT / "localiser_seqs").mkdir(parents=True, exist_ok=True)
    missing = [str(p) for p in PHOTOS.values() if not p.is_file()]
    if missing:
        print(f"real photos not found: {missing}; this benchmark needs ../shared/realdata", file=sys.stderr)
        return 1
    only = [o.strip() for o in args.only.split(",") if o.strip()]
    scs = [sc for sc in SCENARIOS if not only or any(sc.name.startswith(o) for o in only)]
    tasks = [(sc, seed, "ours" if args.quick else "all") for sc in scs
             for seed in (sc.dev_seeds if args.dev else (sc.seed,))]
    tasks.sort(key=lambda t: -t[0].sim["n_frames"])  # the long runs first: the pool then ends together
    with multiprocessing.get_context("fork").Pool(max(args.jobs, 1)) as pool:
        seqs = []
        for r in pool.imap_unordered(_one, tasks):
            seqs.append(r)
            print(r["scenario"], r["seed"], {m: (round(v["inside_box"], 3), round(v["ok_off_vehicle"], 4))
                                             for m, v in r["methods"].items()}, flush=True)
    names = [sc.name for sc in SCENARIOS]
    seqs.sort(key=lambda r: (names.index(r["scenario"]), r["seed"]))
    res = {"dev": args.dev, "opencv": cv2.__version__, "appearance_trackers": available_appearance(),
           "tracker_config": dataclasses.asdict(UgvTrackerConfig()), "scenarios": [dataclasses.asdict(s) for s in scs],
           "sequences": seqs, "pooled": pooled(seqs)}
    OUT.mkdir(parents=True, exist_ok=True)
    name = "localiser" + ("_dev" if args.dev else "") + ("_quick" if args.quick else "") + ("_only" if only else "")
    write_json(OUT / f"{name}.json", res)
    (OUT / f"{name}.md").write_text(markdown(res), encoding="utf-8")
    print((OUT / f"{name}.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
