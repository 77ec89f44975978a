"""The synthetic generator's phases on their own: one :meth:`FlightSimulator.step` per frame,
the world-building phases of :class:`WorldBuilder`, and the phases of ``render_sequence``.

Known answers and invariants, on a tiny flight (14 frames of 480x270, planning frames 0 and 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString

from scenes.coords import apply_homography
from scenes.pathguides import read_pathguides
from synthetic import GT_DIR, SyntheticConfig
from synthetic.drive import RobotState
from synthetic.generate import FlightSimulator
from synthetic.guides import sample_field
from synthetic.ugv_sim import (
    SimConfig,
    _camera,
    _draw_vehicle,
    _drive,
    _motion_blur,
    _twin,
    _zoom_and_roll,
    render_sequence,
)
from synthetic.world import CLASSES, SceneObject, WorldBuilder

CFG = SyntheticConfig.tiny(seed=1, n_frames=14)


@dataclass
class StepRecord:
    """What one ``step()`` saw and did."""

    i: int
    t: float
    due: bool
    t_command_before: float
    t_command: float
    robot_before: RobotState
    guides_before: int
    guides_after: int
    clock_s: float


@dataclass
class Stepped:
    sim: FlightSimulator
    initial: dict[str, Any]
    steps: list[StepRecord]


@pytest.fixture(scope="module")
def stepped(tmp_path_factory: pytest.TempPathFactory) -> Stepped:
    """A simulator stepped through all frames one by one (not finished), with a record of each."""
    sim = FlightSimulator(tmp_path_factory.mktemp("steps"), CFG)
    initial = {"i": sim.i, "clock_s": sim.clock_s, "xy": sim.robot.xy.copy(), "v": sim.robot.v,
               "idle": sim.controller.idle, "t_command": sim.t_command,
               "frames_written": sorted(p.name for p in (sim.out / "frames").iterdir())}
    steps = []
    while not sim.done:
        t = float(sim.times[sim.i])
        due = sim.controller.idle or t - sim.t_command >= CFG.operator_every_s - 1e-9
        before = RobotState(sim.robot.xy.copy(), sim.robot.heading, sim.robot.v, sim.robot.omega)
        n_before, tc_before = len(sim.guides), sim.t_command
        i = sim.step()
        steps.append(StepRecord(i, t, due, tc_before, sim.t_command, before, n_before, len(sim.guides),
                                sim.clock_s))
    return Stepped(sim, initial, steps)


def test_the_simulator_starts_with_the_ugv_at_rest_on_the_trail(stepped: Stepped) -> None:
    sim, init = stepped.sim, stepped.initial
    assert init["i"] == 0 and init["clock_s"] == 0.0 and init["v"] == 0.0
    assert init["idle"] and init["t_command"] == -math.inf
    np.testing.assert_allclose(init["xy"], sim.trail.at(sim.s0))
    assert init["frames_written"] == []  # nothing rendered before the first step
    assert sim.annotated == [0, 4]  # lookahead 4 s = 8 frames: 0 + 8 <= 13, 4 + 8 <= 13, 8 + 8 > 13


def test_each_step_advances_one_frame_and_steps_per_frame_ticks(stepped: Stepped) -> None:
    sim = stepped.sim
    k, dt = CFG.robot.steps_per_frame, sim.dt
    assert dt == pytest.approx(1.0 / (CFG.fps * k))
    assert [s.i for s in stepped.steps] == list(range(CFG.n_frames))
    assert len(sim.drive_log) == CFG.n_frames * k
    for s in stepped.steps:
        assert s.t == pytest.approx(s.i / CFG.fps)
        assert s.clock_s == pytest.approx((s.i + 1) / CFG.fps)  # one frame of driving
        ticks = [row[0] for row in sim.drive_log[s.i * k:(s.i + 1) * k]]
        np.testing.assert_allclose(ticks, s.t + dt * np.arange(1, k + 1))
        # the pose logged at frame i is the one before its control ticks
        np.testing.assert_array_equal(sim.ugv_world[s.i], s.robot_before.xy)
    assert [f.timestamp_s for f in sim.frames] == pytest.approx(list(sim.times))
    with pytest.raises(RuntimeError):
        sim.step()


def test_a_step_moves_the_ugv_within_its_controller_limits(stepped: Stepped) -> None:
    sim, rc = stepped.sim, CFG.robot
    k_px, dt = sim.px_per_m, sim.dt
    log = np.array(sim.drive_log)
    xy = np.vstack([stepped.initial["xy"], log[:, 1:3]])
    step_px = np.hypot(*np.diff(xy, axis=0).T)
    assert step_px.max() <= rc.max_speed_mps * k_px * dt + 1e-9  # speed limit, per tick
    assert log[:, 4].max() <= rc.max_speed_mps + 1e-9
    assert np.abs(log[:, 5]).max() <= math.radians(rc.max_turn_rate_dps) + 1e-9
    speeds = np.concatenate([[0.0], log[:, 4]])
    assert np.diff(speeds).max() <= rc.max_accel_mps2 * dt + 1e-9  # never faster than the accel limit
    moved = step_px > 1e-9
    direction = np.arctan2(*np.diff(xy, axis=0)[moved][:, ::-1].T)
    err = (direction - log[moved, 3] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err).max() < 1e-6  # it drives where it heads (a unicycle)
    assert sample_field(sim.controller.dist, log[:, 1:3]).min() > 0  # never into a lethal cell
    # it does drive: at least 0.3 m/s on average over the 7 s (cruise 1.2 m/s, from rest)
    assert step_px.sum() / k_px >= 0.3 * CFG.n_frames / CFG.fps


def test_the_operator_commands_when_idle_or_due(stepped: Stepped) -> None:
    due = [s.i for s in stepped.steps if s.due]
    assert due == [0, 10]  # idle at the start, then every operator_every_s = 5 s (10 frames)
    for s in stepped.steps:
        if s.due:
            assert s.t_command == s.t  # a route found on that frame
        else:
            assert s.t_command == s.t_command_before
    assert stepped.sim.controller.route is not None


def test_planning_frames_get_five_pathguides_and_labels(stepped: Stepped) -> None:
    sim = stepped.sim
    added = {s.i: s.guides_after - s.guides_before for s in stepped.steps}
    assert added == {i: (1 + CFG.n_alternatives if i in sim.annotated else 0) for i in added}
    labels = sorted(p.stem for p in (sim.out / "labels").iterdir())
    assert labels == [sim.frame_ids[i] for i in sim.annotated]
    slop_px = max(a.endpoint_slop_m for a in CFG.annotators) / CFG.gsd_m
    for g in sim.guides:  # drawn from where the UGV is in that frame (guide 1: where it is clicked)
        i = sim.frame_ids.index(g.frame_id)
        ugv_px = apply_homography(sim.H_fw[i], sim.ugv_world[i][None])[0]
        if g.index == 1:
            assert np.hypot(*(g.start_xy - ugv_px)) <= 4 * slop_px + 1e-9
        else:
            np.testing.assert_allclose(g.start_xy, ugv_px, atol=1e-9)
        assert 0 <= g.target_xy[0] <= CFG.width - 1 and 0 <= g.target_xy[1] <= CFG.height - 1
    g1 = [g for g in sim.guides if g.index == 1]
    assert all(0 < g.extra["horizon_s"] <= CFG.lookahead_s * 1.5 for g in g1)


def test_each_frame_has_inverse_normalised_homographies_and_its_files(stepped: Stepped) -> None:
    sim = stepped.sim
    for i, fid in enumerate(sim.frame_ids):
        both = sim.H_fw[i] @ sim.H_wf[i]  # inverse up to scale: each is normalised to H[2, 2] = 1
        np.testing.assert_allclose(both / both[2, 2], np.eye(3), atol=1e-9)
        assert sim.H_fw[i, 2, 2] == 1.0 and sim.H_wf[i, 2, 2] == pytest.approx(1.0, abs=1e-12)
        assert (sim.out / "frames" / f"{fid}.jpg").is_file()
        mask = cv2.imread(str(sim.out / GT_DIR / "masks" / f"{fid}.png"), cv2.IMREAD_UNCHANGED)
        assert mask is not None and mask.shape == (CFG.height, CFG.width) and mask.max() < len(CLASSES.names)
    # the camera leads the UGV by camera_lead frame widths: the UGV is in the left half of frame 0
    u0 = apply_homography(sim.H_fw[0], sim.ugv_world[0][None])[0]
    assert 0 < u0[0] < CFG.width / 2 and 0 < u0[1] < CFG.height


def test_finish_writes_the_logs_the_steps_made(stepped: Stepped, tmp_path: Path) -> None:
    sim = stepped.sim
    unfinished = FlightSimulator(tmp_path / "u", SyntheticConfig.tiny(seed=1, n_frames=12))
    with pytest.raises(RuntimeError):
        unfinished.finish()
    sim.finish()
    rows = (sim.out / GT_DIR / "drive.csv").read_text().splitlines()
    assert len(rows) == 1 + len(sim.drive_log)
    gt = (sim.out / GT_DIR / "ugv_gt.csv").read_text().splitlines()[1:]
    world = np.array([[float(v) for v in r.split(",")[4:6]] for r in gt])
    np.testing.assert_array_equal(world, sim.ugv_world)
    assert read_pathguides(sim.out / "pathguides.json") is not None
    assert len(sum(read_pathguides(sim.out / "pathguides.json").values(), [])) == len(sim.guides)


# -- world-building phases ---------------------------------------------------------------------


def _poly_pixels(poly: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.bool_]:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
    return m.astype(bool)


def _check_phase(builder: WorldBuilder, placed: list[SceneObject], label: str, *,
                 off_trail: bool = True) -> None:
    h, w = builder.mask.shape
    for obj in placed:
        assert obj.label == label
        geom = shapely.Polygon(obj.polygon)
        c = geom.centroid
        assert builder.placer.coverage.contains(c)  # inside what the camera sees
        assert 0 <= c.x <= w - 1 and 0 <= c.y <= h - 1  # inside the mosaic
        if off_trail:
            assert not geom.intersects(builder.placer.trail_zone)
        inside = _poly_pixels(obj.polygon, (h, w))
        labelled = builder.mask[inside] == CLASSES.id_of(label)
        assert labelled.mean() >= 0.5  # colours and classes painted together


@pytest.fixture
def builder(stepped: Stepped) -> WorldBuilder:
    sim = stepped.sim
    return WorldBuilder(CFG, sim.shape, sim.trail, sim.coverage, np.random.default_rng(3))


def test_world_phases_place_objects_inside_the_mosaic_off_the_trail(builder: WorldBuilder) -> None:
    assert not builder.mask.any() and builder.objects == []  # the ground is background
    phases = [("water", builder.ponds, 1, 2), ("water", builder.stream, 0, 1),
              ("barrier", builder.barriers, 0, 2), ("rock", builder.rocks, 0, 10_000),
              ("bench", builder.benches, 0, 10_000), ("tree", builder.trees, 0, 10_000)]
    for label, phase, lo, hi in phases:
        n0 = len(builder.objects)
        placed = phase()
        assert builder.objects[n0:] == placed
        assert lo <= len(placed) <= hi, label
        _check_phase(builder, placed, label)
    assert len(builder.placer.taken) == len(builder.objects)
    assert {o.label for o in builder.objects} >= {"water", "rock", "tree"}


def test_trail_rocks_lie_on_the_trail_away_from_the_start(builder: WorldBuilder) -> None:
    cfg, trail = CFG, builder.trail
    start_s = float(trail.s[len(trail.s) // 3])
    placed = builder.trail_rocks(start_s)
    assert len(placed) >= 3  # 14 per 100 m of a trail of about 100 m
    _check_phase(builder, placed, "rock", off_trail=False)
    centre = LineString(trail.xy)
    for obj in placed:
        c = shapely.Polygon(obj.polygon).centroid
        assert centre.distance(c) <= 0.8 * trail.half_width_px + cfg.px(0.35)  # on it or at its edge
        s = trail.project(np.array([c.x, c.y]), start_s, window_px=float(trail.s[-1]))
        assert abs(s - start_s) >= cfg.px(4.0) - cfg.px(0.5)  # the UGV starts on a clear stretch


def test_count_is_poisson_in_the_covered_area(builder: WorldBuilder) -> None:
    counts = [builder.count(1.0) for _ in range(400)]
    expected = builder.area_m2 / 100.0 * CFG.density
    assert np.mean(counts) == pytest.approx(expected, rel=0.1)
    assert builder.count(0.0) == 0


# -- render_sequence phases ----------------------------------------------------------------------


def test_the_vehicle_stops_and_stays_in_the_safe_rectangle() -> None:
    cfg = SimConfig(width=320, height=240, n_frames=60, seed=2)
    rng = np.random.default_rng(0)
    _zoom_and_roll(cfg, rng)
    track = _drive(cfg, (1100, 700), rng)
    assert track.pos.shape == (60, 2) and len(track.stop) == 60 // 14
    assert 0.35 * 60 <= track.stop.start <= 0.5 * 60
    steps = np.hypot(*np.diff(track.pos, axis=0).T)
    for i in track.stop:  # standing still during the stop
        assert steps[i] == 0.0
    assert steps.max() <= 1.3 * cfg.speed_px + 1e-9
    assert np.all(track.pos > 0) and np.all(track.pos < [1100, 700])


def test_the_camera_keeps_the_frame_on_the_photo() -> None:
    cfg = SimConfig(width=320, height=240, n_frames=40, seed=5)
    rng = np.random.default_rng(1)
    scale, rot = _zoom_and_roll(cfg, rng)
    assert scale[0] == pytest.approx(cfg.photo_px_per_px) and scale[-1] == pytest.approx(cfg.zoom)
    track = _drive(cfg, (1100, 700), rng)
    Hs = _camera(cfg, (1100, 700), scale, rot, track.pos, rng)
    corners = np.array([[0, 0], [319, 0], [319, 239], [0, 239]], float)
    for H in Hs:
        c = apply_homography(H, corners)
        assert c.min() >= 0 and np.all(c.max(0) <= [1100, 700])


def test_motion_blur_only_above_one_and_a_half_pixels() -> None:
    frame = np.zeros((40, 40, 3), np.float32)
    frame[20, 20] = 90.0
    assert _motion_blur(frame, np.array([1.0, 1.0])) is None  # 0.6 * 1.41 px < 1.5 px
    out = _motion_blur(frame, np.array([5.0, 0.0]))
    assert out is not None
    assert out.sum() == pytest.approx(frame.sum(), rel=1e-5)  # smears, keeps the light
    row = out[20, :, 0]
    assert np.count_nonzero(row) == 3 and np.count_nonzero(out[:, 20, 0]) == 1  # along the motion


def test_the_vehicle_box_and_grain_are_drawn_only_in_the_frame() -> None:
    square = np.array([[10, 12], [20, 12], [20, 18], [10, 18]], float)
    frame = np.zeros((40, 60, 3), np.float32)
    rng = np.random.default_rng(0)
    box, cover = _draw_vehicle(frame, [(square, (200, 100, 50))], rng)
    np.testing.assert_array_equal(box, [10, 12, 20, 18])
    assert cover[15, 15] == pytest.approx(1.0) and cover[30, 40] == 0.0
    assert frame[15, 15, 0] > 150 and frame[30, 40].sum() == 0.0
    off = np.zeros_like(frame)
    state = rng.bit_generator.state
    box2, cover2 = _draw_vehicle(off, [(square + 500, (200, 100, 50))], rng)
    assert box2[0] == 510 and not cover2.any() and not off.any()
    assert rng.bit_generator.state == state  # no grain drawn for a vehicle out of the frame


def test_render_sequence_events_match_its_ground_truth() -> None:
    rng = np.random.default_rng(0)
    photo = np.asarray(cv2.GaussianBlur(rng.integers(0, 256, (500, 700, 3)).astype(np.uint8), (0, 0), 2.0),
                       np.uint8)
    seq = render_sequence(photo, SimConfig(width=160, height=120, n_frames=30, seed=3))
    assert len(seq.jpeg) == 30 and seq.load("f0000").shape == (120, 160, 3)
    assert list(seq.events)[-3:] == ["stop", "shadow", "occluded"]  # "blur" first when any
    assert seq.events["shadow"] == [int(i) for i in np.flatnonzero(seq.shadowed > 0.3)]
    assert seq.events["occluded"] == [int(i) for i in np.flatnonzero(seq.occluded > 0.2)]
    assert np.all((seq.shadowed >= 0) & (seq.shadowed <= 1))


def test_a_u_turn_a_long_stop_and_the_look_alikes_drive_as_configured() -> None:
    cfg = SimConfig(width=320, height=240, n_frames=120, seed=4, u_turn_at=0.2, u_turn_frames=30, stop_at=0.6,
                    stop_frames=30)
    rng = np.random.default_rng(0)
    _zoom_and_roll(cfg, rng)
    track = _drive(cfg, (1100, 700), rng)
    assert track.stop == range(72, 102)
    assert track.heading[24 + 30] - track.heading[24] == pytest.approx(np.pi)  # turned round in 30 frames
    convoy, on = _twin(track, SimConfig(n_frames=120, twin=True, twin_mode="convoy", twin_lag=35,
                                        stop_frames=30), meet=59)
    assert not on[:35].any() and on[35:].all()
    np.testing.assert_allclose(convoy.pos[50], track.pos[15])  # where the vehicle was 35 frames before
    parked, on = _twin(track, SimConfig(n_frames=120, twin=True, twin_mode="parked", twin_offset=1.5), meet=40)
    assert on.all() and np.ptp(parked.pos, axis=0).max() == 0.0  # it never moves
    assert np.linalg.norm(parked.pos[0] - track.pos[40]) == pytest.approx(1.5 * track.length)
    with pytest.raises(ValueError, match="twin_lag"):
        SimConfig(n_frames=120, twin=True, twin_mode="convoy", twin_lag=20, stop_frames=30)


def test_the_vehicle_casts_its_shadow_beside_it() -> None:
    rng = np.random.default_rng(0)
    photo = np.asarray(cv2.GaussianBlur(rng.integers(90, 200, (500, 700, 3)).astype(np.uint8), (0, 0), 2.0),
                       np.uint8)
    common = {"width": 200, "height": 150, "n_frames": 20, "seed": 1, "vehicle_px": 30.0, "blur": False,
              "noise": 0.0, "shadow": False, "occlusion": False}
    lit = render_sequence(photo, SimConfig(**common))  # type: ignore[arg-type]
    shaded = render_sequence(photo, SimConfig(**common, own_shadow=True))  # type: ignore[arg-type]
    np.testing.assert_array_equal(lit.boxes_px, shaded.boxes_px)
    a, b = lit.load("f0000").astype(float), shaded.load("f0000").astype(float)
    darker = (a - b).mean(axis=2) > 20
    x0, y0, x1, y1 = lit.boxes_px[0]
    ys, xs = np.nonzero(darker)
    assert darker.sum() > 0.1 * (x1 - x0) * (y1 - y0)  # a shadow of a good part of the vehicle's size
    inside = (xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1)
    assert inside.mean() < 0.6  # mostly beside the vehicle, not on it
