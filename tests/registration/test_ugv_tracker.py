"""The UGV localiser (``--ugv track``) on small synthetic sequences over a real photo.

Known answers from :mod:`synthetic.ugv_sim` (true boxes and homographies): the
localiser stays on the vehicle from a box or a point seed; an occluded, vanished or
out-of-frame vehicle is ``lost`` with a reason, never ``ok`` off the vehicle; it
re-acquires after an occlusion; a tracker that drifts off the vehicle is caught.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from registration.geometry import compose
from registration.ugv_tracker import UgvSeed, UgvTrackerConfig, estimate_box_wh, track_ugv
from scenes.coords import apply_homography
from scenes.errors import ConfigError, DataFormatError
from synthetic.ugv_sim import SimConfig, SimSequence, render_sequence
from tests._paths import REALDATA

REAL = REALDATA / "drone_dataset_brighton_beach" / "images"
W, H = 320, 240


def _ground() -> NDArray[np.uint8]:
    """A real nadir photo (canopy, road), downscaled. The known answers below are for real
    terrain (a sprite on a studio-photo mosaic is not a nadir scene), so without the photo
    the tests skip rather than pass or fail on something else."""
    photo = REAL / "DJI_0025.JPG"
    if not photo.is_file():
        pytest.skip(f"{photo} not present (set UDAV_REALDATA to the shared realdata folder)")
    img = cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2RGB)
    return np.asarray(cv2.resize(img, (1400, 788), interpolation=cv2.INTER_AREA), dtype=np.uint8)


@pytest.fixture(scope="module")
def seq() -> SimSequence:
    return render_sequence(_ground(), SimConfig(width=W, height=H, n_frames=60, seed=7, occlusion=False,
                                                rotation_deg=10.0, zoom=0.8))


def _box_seed(s: SimSequence) -> UgvSeed:
    x0, y0, x1, y1 = s.boxes_px[0]
    return UgvSeed.from_box(s.frame_ids[0], x0, y0, x1, y1)


def _inside(s: SimSequence, i: int, xy: NDArray[np.float64], margin: float = 0.0) -> bool:
    x0, y0, x1, y1 = s.boxes_px[i]
    return bool(x0 - margin <= xy[0] <= x1 + margin and y0 - margin <= xy[1] <= y1 + margin)


def _hide(img: NDArray[np.uint8], box: NDArray[np.float64], grow: float) -> NDArray[np.uint8]:
    """Paint a dark-green crown over the box grown by ``grow`` px (a full occlusion)."""
    out = img.copy()
    c = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
    r = int(round(max(box[2] - box[0], box[3] - box[1]) / 2 + grow))
    cv2.circle(out, (int(round(c[0])), int(round(c[1]))), r, (35, 80, 30), -1)
    rng = np.random.default_rng(0)
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.circle(mask, (int(round(c[0])), int(round(c[1]))), r, 1, -1)
    noise = rng.normal(0, 12, img.shape).astype(np.float32)
    return np.where(mask[..., None] > 0, np.clip(out + noise, 0, 255), out).astype(np.uint8)


def _erase(img: NDArray[np.uint8], box: NDArray[np.float64]) -> NDArray[np.uint8]:
    """Remove the vehicle: inpaint its box from the surrounding ground."""
    mask = np.zeros(img.shape[:2], np.uint8)
    x0, y0, x1, y1 = np.round(box).astype(int)
    mask[max(y0 - 2, 0):y1 + 3, max(x0 - 2, 0):x1 + 3] = 255
    return np.asarray(cv2.inpaint(img, mask, 3, cv2.INPAINT_TELEA), dtype=np.uint8)


@pytest.mark.parametrize("seed_kind", ["box", "point"])
def test_stays_on_the_vehicle(seq: SimSequence, seed_kind: str) -> None:
    seed = _box_seed(seq) if seed_kind == "box" else UgvSeed(seq.frame_ids[0], _box_seed(seq).xy_px)
    obs = track_ugv(seq.frame_ids, seq.load, seq.true_H, seed)
    inside = [_inside(seq, i, obs[f].xy_px) for i, f in enumerate(seq.frame_ids)]
    ok = [obs[f].ok for f in seq.frame_ids]
    assert np.mean(inside) >= 0.9
    assert np.mean(ok) >= 0.8
    assert not any(k and not ins for k, ins in zip(ok, inside, strict=True)), "ok but off the vehicle"
    assert obs[seq.frame_ids[0]].meta["seed"] == seed_kind
    assert all(0.0 <= obs[f].confidence <= 1.0 for f in seq.frame_ids)


def test_point_seed_estimates_the_vehicle_size(seq: SimSequence) -> None:
    w, h = estimate_box_wh(seq.load(seq.frame_ids[0]), _box_seed(seq).xy_px, 12.0)
    tw = seq.boxes_px[0, 2] - seq.boxes_px[0, 0]
    th = seq.boxes_px[0, 3] - seq.boxes_px[0, 1]
    assert max(w, h) == pytest.approx(max(tw, th), rel=0.5)


def test_occlusion_is_lost_with_a_reason_then_reacquired(seq: SimSequence) -> None:
    hidden = range(20, 28)

    def load(fid: str) -> NDArray[np.uint8]:
        i = seq.frame_ids.index(fid)
        img = seq.load(fid)
        return _hide(img, seq.boxes_px[i], grow=6.0) if i in hidden else img

    obs = track_ugv(seq.frame_ids, load, seq.true_H, _box_seed(seq))
    during = [obs[seq.frame_ids[i]] for i in hidden]
    assert sum(not o.ok for o in during) >= len(during) - 1
    assert all(o.reason for o in during if not o.ok)
    for i, f in enumerate(seq.frame_ids):
        if obs[f].ok:
            assert i not in hidden or _inside(seq, i, obs[f].xy_px), f"frame {i}: ok on the crown"
    after = [obs[f] for f in seq.frame_ids[34:]]
    assert np.mean([o.ok for o in after]) >= 0.5, "not re-acquired after the occlusion"
    assert all(_inside(seq, 34 + j, o.xy_px) for j, o in enumerate(after) if o.ok)
    assert any(o.meta.get("reacquired") for o in obs.values())


def test_vanished_vehicle_turns_lost_not_ok(seq: SimSequence) -> None:
    gone = 25

    def load(fid: str) -> NDArray[np.uint8]:
        i = seq.frame_ids.index(fid)
        img = seq.load(fid)
        return _erase(img, seq.boxes_px[i]) if i >= gone else img

    obs = track_ugv(seq.frame_ids, load, seq.true_H, _box_seed(seq))
    late = [obs[f] for f in seq.frame_ids[gone + 3:]]
    assert not any(o.ok for o in late), [(o.frame_id, o.confidence) for o in late if o.ok]
    assert all(o.status == "lost" and o.reason for o in late)
    assert np.mean([obs[f].ok for f in seq.frame_ids[:gone]]) >= 0.8


class _DriftingTracker:
    """An appearance tracker that slides steadily off its target (1.5 canvas px/frame)."""

    def init(self, image: NDArray[np.uint8], box: tuple[int, int, int, int]) -> None:
        self.box = [float(v) for v in box]

    def update(self, image: NDArray[np.uint8]) -> tuple[bool, tuple[float, ...]]:
        self.box[0] += 1.5
        self.box[1] += 1.0
        return True, tuple(self.box)


def test_a_tracker_drifting_off_the_vehicle_turns_lost(seq: SimSequence) -> None:
    gone = 15  # with the vehicle gone only the drifting tracker proposes a position near it

    def load(fid: str) -> NDArray[np.uint8]:
        i = seq.frame_ids.index(fid)
        return _erase(seq.load(fid), seq.boxes_px[i]) if i >= gone else seq.load(fid)

    obs = track_ugv(seq.frame_ids, load, seq.true_H, _box_seed(seq), tracker_factory=_DriftingTracker)
    for i, f in enumerate(seq.frame_ids):
        if obs[f].ok:
            assert i < gone + 3 and _inside(seq, i, obs[f].xy_px), f"frame {i}: ok off the vehicle"
    late = [obs[f] for f in seq.frame_ids[gone + 3:]]
    assert all(o.status == "lost" for o in late)
    # with the vehicle present, a drifting tracker is overruled by the other evidence
    obs2 = track_ugv(seq.frame_ids, seq.load, seq.true_H, _box_seed(seq), tracker_factory=_DriftingTracker)
    assert all(_inside(seq, i, obs2[f].xy_px) for i, f in enumerate(seq.frame_ids) if obs2[f].ok)
    assert np.mean([obs2[f].ok for f in seq.frame_ids]) >= 0.7


def test_leaving_the_frame_is_not_ok(seq: SimSequence) -> None:
    """The camera pans away (a moving crop of the frames): off-frame frames are never ok."""
    cw = 120
    centres = seq.centres_px
    # the crop follows the vehicle, then pans right past it from frame 30 on
    off = np.array([int(np.clip(centres[i, 0] - cw / 2 + max(0, i - 30) * 6.0, 0, W - cw)) for i in range(60)])

    def T(o: int) -> NDArray[np.float64]:
        return np.array([[1.0, 0, o], [0, 1, 0], [0, 0, 1]])

    def load(fid: str) -> NDArray[np.uint8]:
        i = seq.frame_ids.index(fid)
        return seq.load(fid)[:, off[i]:off[i] + cw].copy()

    def step(a: str, b: str) -> NDArray[np.float64]:
        ia, ib = seq.frame_ids.index(a), seq.frame_ids.index(b)
        return compose(np.linalg.inv(T(off[ia])), seq.true_H(a, b), T(off[ib]))

    x0, y0, x1, y1 = seq.boxes_px[0]
    seed = UgvSeed.from_box(seq.frame_ids[0], x0 - off[0], y0, x1 - off[0], y1)
    obs = track_ugv(seq.frame_ids, load, step, seed)
    outside = [i for i in range(60) if not 0 <= centres[i, 0] - off[i] < cw]
    assert len(outside) >= 5
    assert not any(obs[seq.frame_ids[i]].ok for i in outside)
    assert any("outside the frame" in obs[seq.frame_ids[i]].reason for i in outside)


def test_cut_chain_ends_the_track(seq: SimSequence) -> None:
    ids = seq.frame_ids[:20]

    def step(a: str, b: str) -> NDArray[np.float64] | None:
        return None if b == ids[10] else seq.true_H(a, b)

    obs = track_ugv(ids, seq.load, step, _box_seed(seq))
    assert all(obs[f].status == "missing" and "chain cut" in obs[f].reason for f in ids[10:])
    with pytest.raises(DataFormatError, match="seed frame"):
        track_ugv(ids, seq.load, step, UgvSeed("nope", np.array([10.0, 10.0])))
    flat = np.full((H, W, 3), 128, np.uint8)
    with pytest.raises(DataFormatError, match="no texture"):
        track_ugv(ids, lambda f: flat, step, UgvSeed(ids[0], np.array([100.0, 100.0]), (10.0, 8.0)))
    with pytest.raises(ConfigError, match="appearance"):
        UgvTrackerConfig(appearance="nope")  # type: ignore[arg-type]


def write_sim_flight(seq: SimSequence, root: Path, reg: Path, n: int, fps: float,
                     waypoints: NDArray[np.float64]) -> None:
    """The first ``n`` frames of ``seq`` as a flight folder at ``root`` (PNG frames at ``fps``,
    one PathGuide 1 along ``waypoints`` on the first frame, the UGV boxed in LabelMe there
    only), registered by `udav register` into ``reg``."""
    from ingest.writer import write_flight, write_labelme
    from pipeline.cli import main
    from scenes.frames import Frame
    from scenes.pathguides import PathGuide
    from scenes.trajectory import Trajectory

    (root / "frames").mkdir(parents=True)
    frames = []
    for i, f in enumerate(seq.frame_ids[:n]):
        p = root / "frames" / f"{f}.png"
        cv2.imwrite(str(p), cv2.cvtColor(seq.load(f), cv2.COLOR_RGB2BGR))
        frames.append(Frame(f, p, i / fps))
    wp = np.asarray(waypoints, dtype=np.float64)
    guide = PathGuide(seq.frame_ids[0], 1, wp[0], wp[-1], Trajectory(wp, seq.frame_ids[0], "pathguide"))
    write_flight(root, "sim", frames, pathguides={seq.frame_ids[0]: [guide]})
    x0, y0, x1, y1 = seq.boxes_px[0]
    (root / "labels").mkdir()
    write_labelme(root / "labels" / f"{seq.frame_ids[0]}.json",
                  [{"label": "ugv", "shape_type": "rectangle", "points": [[x0, y0], [x1, y1]]}],
                  f"../frames/{seq.frame_ids[0]}.png", H, W)
    assert main(["register", "--sequence", str(root), "--out", str(reg), "--quiet", "--no-cycle-checks"]) == 0


def test_cli_tracks_with_ugv_track(seq: SimSequence, tmp_path: Path) -> None:
    """`udav register` then `udav tracks --ugv track`, seeded by a LabelMe rectangle."""
    from pipeline.cli import main
    from scenes.records import read_references

    n = 16
    root, reg = tmp_path / "flight", tmp_path / "reg"
    c = seq.centres_px
    target = apply_homography(compose(np.linalg.inv(seq.H_photo_from_frame[0]), seq.H_photo_from_frame[n - 1]),
                              c[n - 1][None])[0]  # where the UGV ends, in frame 0 px
    write_sim_flight(seq, root, reg, n, 1.0, np.array([c[0], (c[0] + target) / 2, target]))
    out = tmp_path / "executed.jsonl"
    assert main(["tracks", "--sequence", str(root), "--registration", str(reg), "--queries", str(root),
                 "--out", str(out), "--ugv", "track"]) == 0
    recs = read_references(out, kind="executed")
    status: list[dict[str, Any]] = json.loads(Path(str(out) + ".status.json").read_text())
    assert len(recs) == 1 and len(recs[0].waypoints) >= 2 and status[0]["status"] == "ok"
    prov = recs[0].extra["provenance"] if hasattr(recs[0], "extra") else []
    assert not prov or all(p["ugv_source"] == "track" for p in prov)


def test_a_vehicle_larger_than_the_canvas_is_tracked_not_refused() -> None:
    """A seed box larger than the canvas (80 px on a 64 px canvas, as a 300 px boat on the
    default 256 px one) is shrunk onto it, area-averaged, instead of being refused with "no
    texture"; it is never ok off the vehicle. A flat seed is refused with its measured contrast."""
    big = render_sequence(_ground(), SimConfig(width=W, height=H, n_frames=30, seed=7, occlusion=False,
                                               rotation_deg=10.0, zoom=0.9, vehicle_px=80.0, speed_px=17.6))
    x0, y0, x1, y1 = big.boxes_px[0]
    assert x1 - x0 > 64
    obs = track_ugv(big.frame_ids, big.load, big.true_H, UgvSeed.from_box(big.frame_ids[0], x0, y0, x1, y1),
                    UgvTrackerConfig(canvas_px=64))
    ok = [obs[f].ok for f in big.frame_ids[1:]]
    assert any(ok)
    assert all(_inside(big, i + 1, obs[f].xy_px) for i, f in enumerate(big.frame_ids[1:]) if obs[f].ok)
    flat = np.full((H, W, 3), 128, np.uint8)
    with pytest.raises(DataFormatError, match=r"grey levels vary by 0\.00 .*Fix: check that the seed lies on"):
        track_ugv(big.frame_ids[:2], lambda f: flat, big.true_H,
                  UgvSeed(big.frame_ids[0], np.array([100.0, 100.0]), (10.0, 8.0)))


# ----------------------------------------------------------------------------- identity
def test_a_twin_passing_while_the_vehicle_is_hidden_is_never_ok() -> None:
    """A second vehicle of the same look drives the same road the other way and passes just
    as the UGV is under the tree crown (``twin_meets: crown``): the localiser must not take
    it for the UGV. The twin moves against the UGV's heading, and it has been followed as another
    vehicle since it came near, so it is rejected: at most 1 ok frame lands on it, against 31 of
    96 with both rules switched off (``max_counter_angle_deg: 180``, ``others_within_sizes: 0``;
    checked below, and each rule alone)."""
    s = render_sequence(_ground(), SimConfig(width=640, height=360, n_frames=120, seed=3, twin=True,
                                             twin_offset=1.2, twin_meets="crown"))
    assert s.twin_boxes_px is not None and s.events["twin_near"]
    twin_boxes = s.twin_boxes_px

    def run(cfg: UgvTrackerConfig) -> tuple[int, int, int]:
        """(ok frames on the twin, ok frames off the UGV, frames inside the UGV's box)."""
        obs = track_ugv(s.frame_ids, s.load, s.true_H, _box_seed(s), cfg)
        on_twin = off = 0
        for i, f in enumerate(s.frame_ids[1:], 1):
            o = obs[f]
            if not o.ok:
                continue
            xy = np.asarray(o.xy_px)
            off += not _inside(s, i, xy)
            tb = twin_boxes[i]
            on_twin += bool(np.isfinite(tb).all() and tb[0] <= xy[0] <= tb[2] and tb[1] <= xy[1] <= tb[3])
        return on_twin, off, sum(_inside(s, i, np.asarray(obs[f].xy_px)) for i, f in enumerate(s.frame_ids))

    on_twin, off, inside = run(UgvTrackerConfig())
    assert on_twin <= 1 and off <= 1 and inside >= 0.9 * len(s.frame_ids)
    # each identity rule alone keeps the twin off: the twin, followed since it came near, is
    # "another vehicle"; its motion against the heading is too
    for alone in (UgvTrackerConfig(max_counter_angle_deg=180.0), UgvTrackerConfig(others_within_sizes=0)):
        twin_alone, off_alone, _ = run(alone)
        assert twin_alone <= 1 and off_alone <= 1
    blind_twin, blind_off, _ = run(UgvTrackerConfig(max_counter_angle_deg=180.0, others_within_sizes=0))
    assert blind_twin >= 20 and blind_off >= 20  # the scene does fool a localiser without the rules


def test_a_candidate_moving_against_the_heading_is_another_vehicle() -> None:
    from types import SimpleNamespace

    from registration.ugv_tracker import _Candidate, _Evidence

    cfg = UgvTrackerConfig()
    ev = SimpleNamespace(vel=np.array([3.0, 0.0]), lost_for=0, cfg=cfg)

    def cand(step: list[float] | None) -> _Candidate:
        return _Candidate(np.zeros(2), "motion", 0.9, 0.5, 0.0, 0.9, None if step is None else np.array(step))

    why = _Evidence.counter_moving(ev, cand([-3.0, 0.5]))  # type: ignore[arg-type]
    assert why.startswith("motion moves 171 deg away from the vehicle's heading") and "another vehicle" in why
    assert _Evidence.counter_moving(ev, cand([2.0, 2.0])) == ""  # type: ignore[arg-type]  # a turn
    assert _Evidence.counter_moving(ev, cand([-0.5, 0.0])) == ""  # type: ignore[arg-type]  # too slow to tell
    assert _Evidence.counter_moving(ev, cand(None)) == ""  # type: ignore[arg-type]
    ev.lost_for = cfg.coast_frames + 1  # the heading is stale
    assert _Evidence.counter_moving(ev, cand([-3.0, 0.0])) == ""  # type: ignore[arg-type]


def test_two_look_alikes_equally_near_the_prediction_are_ambiguous() -> None:
    from types import SimpleNamespace

    from registration.ugv_tracker import UgvTracker, _Candidate

    trk = UgvTracker(UgvTrackerConfig())
    ev = SimpleNamespace(pred=np.array([100.0, 100.0]), size=10.0)

    def scored(x: float, y: float, conf: float, ok: float = 1.0) -> tuple[float, float, _Candidate, float, str]:
        c = _Candidate(np.array([x, y]), "motion", conf, 0.5, 0.0, conf)
        return (ok, conf, c, conf, "" if ok else "rejected")

    twins = [scored(106, 100, 0.90), scored(94, 101, 0.86)]  # 12 px apart, both 6 px from the prediction
    assert trk.rival(ev, twins).startswith("ambiguous: two vehicle-like candidates 12 canvas px apart")  # type: ignore[arg-type]
    assert trk.rival(ev, [scored(101, 100, 0.90), scored(120, 100, 0.88)]) == ""  # type: ignore[arg-type]  # nearer wins
    assert trk.rival(ev, [scored(106, 100, 0.90), scored(94, 101, 0.60)]) == ""  # type: ignore[arg-type]  # clearly worse
    assert trk.rival(ev, [scored(106, 100, 0.90), scored(103, 100, 0.89)]) == ""  # type: ignore[arg-type]  # the same object
    assert trk.rival(ev, [scored(106, 100, 0.90), scored(94, 101, 0.89, ok=0.0)]) == ""  # type: ignore[arg-type]
