"""The sample world's UGV drives itself and its annotators draw like people (issue: a sample
world whose physical-path table means something).

* the controller's limits hold (speed, turn rate) and the executed track never enters a
  lethal cell, on a whole generated flight and on hand-made fields;
* annotators do not see the future: change the UGV's future and the PathGuides of the
  earlier frame stay the same;
* every parameter of the annotators, the operator, the UGV and the terrain reaches the
  output;
* the recovered executed track stays within a stated tolerance of the true one
  (tests/registration/test_sample_flight.py, with the registration fixtures).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from scenes.coords import xy_to_rc
from synthetic import SyntheticConfig, generate_flight
from synthetic.annotator import (
    DEFAULT_STYLES,
    OPERATOR_STYLE,
    AnnotatorStyle,
    draw_guide,
    on_background,
)
from synthetic.drive import Controller, RobotConfig, RobotState
from synthetic.guides import sample_field
from synthetic.truth import read_ground_truth

pytestmark = pytest.mark.slow

#: A tiny flight with rocks on the trail and two people crossing it: the UGV has to react.
WORLD = SyntheticConfig.tiny(seed=3, n_frames=30, trail_obstacles_per_100m=20.0, crossers=2)


def _drive(root: Path) -> np.ndarray:
    with (root / "ground_truth" / "drive.csv").open() as fh:
        return np.array([[float(v) for v in row.values()] for row in csv.DictReader(fh)])


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_flight(tmp_path_factory.mktemp("world") / "w", WORLD)


def test_controller_limits_hold_on_a_whole_flight(world: Path) -> None:
    drive = _drive(world)
    t, x, y, _, speed, turn = drive.T
    r = WORLD.robot
    assert speed.max() <= r.max_speed_mps + 1e-6 and speed.min() >= 0.0  # drive.csv keeps 6 decimals
    assert np.abs(turn).max() <= math.radians(r.max_turn_rate_dps) + 1e-6
    step = np.hypot(np.diff(x), np.diff(y)) * WORLD.gsd_m / np.diff(t)
    assert step.max() <= r.max_speed_mps * (1 + 1e-6)  # realised, slip included
    assert speed.mean() > 0.3 * WORLD.ugv_speed_mps   # and it does drive (it stops for rocks, people, commands)


def test_executed_track_never_enters_a_lethal_cell(world: Path) -> None:
    """Every control step's position (and the straight move between two steps) lies on
    background of the world's class mask; in every frame the UGV stands on background of the
    frame's true mask, which holds the moving people and animals at that time."""
    import cv2

    wmask = cv2.imread(str(world / "ground_truth" / "world_mask.png"), cv2.IMREAD_UNCHANGED)
    _, x, y, *_ = _drive(world).T
    seg = np.linspace(0.0, 1.0, 5)[:, None]
    dense = np.concatenate([np.column_stack([x[:-1], y[:-1]]) * (1 - s) + np.column_stack([x[1:], y[1:]]) * s
                            for s in seg])
    rc = xy_to_rc(dense)
    assert np.all(wmask[rc[:, 0], rc[:, 1]] == 0)
    gt = read_ground_truth(world)
    for fid in gt.frame_ids:
        r, c = xy_to_rc(gt.ugv_xy[fid][None])[0]
        if 0 <= r < WORLD.height and 0 <= c < WORLD.width:
            assert gt.mask(fid)[r, c] == 0, fid


def _field(h: int, w: int, rocks: list[tuple[float, float, float]]) -> np.ndarray:
    import cv2

    free = np.ones((h, w), np.uint8)
    for cx, cy, rad in rocks:
        cv2.circle(free, (int(cx), int(cy)), int(rad), 0, -1)
    return cv2.distanceTransform(free, cv2.DIST_L2, 5)


def _run(ctrl: Controller, st: RobotState, seconds: float, dt: float = 0.05) -> list[RobotState]:
    out = [st]
    for k in range(int(seconds / dt)):
        st = ctrl.step(st, k * dt, dt)
        out.append(st)
    return out


def test_the_hand_made_field_is_the_distance_to_the_rock() -> None:
    """The field the controller tests below steer by: known distances of a hand-made mask (the
    rock of radius 8 px round (150, 50) covers x = 142..158 on row 50; the image border is not
    an obstacle)."""
    dist = _field(100, 300, [(150, 50, 8)])
    assert dist.shape == (100, 300)
    assert dist[50, 150] == 0 and dist[50, 142] == 0 and dist[50, 158] == 0  # inside the rock
    assert dist[50, 141] == pytest.approx(1.0) and dist[50, 159] == pytest.approx(1.0)
    assert dist[50, 170] == pytest.approx(12.0) and dist[50, 0] == pytest.approx(142.0)
    assert dist[50, 299] == pytest.approx(141.0)
    assert _field(10, 20, []).min() > 1e6  # no rock: nothing is near an obstacle


def test_pure_pursuit_goes_round_a_rock_and_stops_at_the_goal() -> None:
    dist = _field(100, 300, [(150, 50, 8)])
    cfg = RobotConfig(slip=0.0, heading_noise_dps=0.0)
    ctrl = Controller(cfg, 25.0, 1.2, dist,
                      lambda t: (np.zeros((0, 2)), np.zeros(0)), np.random.default_rng(0))
    ctrl.set_route([[20, 50], [280, 50]])  # straight through the rock
    states = _run(ctrl, RobotState(np.array([20.0, 50.0]), 0.0), 30.0)
    xy = np.array([s.xy for s in states])
    assert np.hypot(*(xy[-1] - [280, 50])) <= RobotConfig().goal_tolerance_m * 25 + 25 * 0.5  # may overshoot a little
    # the clearance drive.py promises: a squeeze never brings the centre nearer than half the
    # body radius (10 px) to a lethal cell, measured on the field it steers by ...
    body = cfg.body_radius_m * 25
    assert sample_field(dist, xy).min() >= 0.5 * body
    # ... and on the rock itself (radius 8 px; 1 px for the rasterised circle's edge)
    assert (np.hypot(*(xy - [150, 50]).T) - 8).min() >= 0.5 * body - 1.0
    level = np.abs(xy[:, 0] - 150) <= 1.0  # it went round: level with the rock it is off the line
    assert level.any() and (np.abs(xy[level, 1] - 50) >= 8 + 0.5 * body).all()
    assert abs(states[-1].v) < 1e-6  # stopped


def test_an_agent_crossing_ahead_stops_the_robot_short_of_it() -> None:
    dist = _field(100, 300, [])
    person = np.array([[150.0, 50.0]])

    def agents(t: float) -> tuple[np.ndarray, np.ndarray]:
        return (person, np.array([8.0])) if t < 6.0 else (np.zeros((0, 2)), np.zeros(0))

    cfg = RobotConfig(slip=0.0, heading_noise_dps=0.0)
    ctrl = Controller(cfg, 25.0, 1.2, dist, agents, np.random.default_rng(0))
    ctrl.set_route([[20, 50], [280, 50]])
    states = _run(ctrl, RobotState(np.array([20.0, 50.0]), 0.0), 12.0)
    t = np.arange(len(states)) * 0.05
    xy = np.array([s.xy for s in states])
    gap = np.hypot(*(xy[t < 6.0] - person[0]).T)
    assert gap.min() >= 8.0 + cfg.body_radius_m * 25 - 1e-6  # kept its distance while the person stood there
    assert xy[-1, 0] > 200  # and drove on once the way was free


# ----------------------------------------------------------------------------- the future
def _guides(root: Path) -> dict[str, Any]:
    import json

    return json.loads((root / "pathguides.json").read_text())["frames"]


def test_annotators_do_not_see_the_future(tmp_path: Path) -> None:
    """Two flights whose UGVs drive differently from t = 0 on (other slip and lag): the first
    planning frame's picture and all its PathGuides are identical, the later ones are not."""
    a = generate_flight(tmp_path / "a", WORLD)
    b = generate_flight(tmp_path / "b", dataclasses.replace(
        WORLD, robot=dataclasses.replace(WORLD.robot, slip=0.25, lag_s=0.8, heading_noise_dps=12.0)))
    ga, gb = _guides(a), _guides(b)
    first = sorted(ga)[0]
    assert ga[first] == gb[first]
    assert (a / "frames" / f"{first}.jpg").read_bytes() == (b / "frames" / f"{first}.jpg").read_bytes()
    assert any(ga[f] != gb.get(f) for f in sorted(ga)[1:])
    assert not np.allclose(_drive(a)[:, 1:3], _drive(b)[:, 1:3])


# ----------------------------------------------------------------------------- parameters
def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for name in ("pathguides.json", "ugv.csv", "ground_truth/drive.csv", "ground_truth/ugv_gt.csv"):
        h.update((root / name).read_bytes())
    return h.hexdigest()


#: One style draws everything, the robot reaches each route's end (commands every 5 s for a
#: 3 s horizon), rocks and crossers in the way: each knob has something to act on.
PARAMS = dataclasses.replace(WORLD, annotate_every=10, lookahead_s=3.0, n_frames=30,
                             annotators=(DEFAULT_STYLES[1],))


def _changes() -> list[tuple[str, SyntheticConfig]]:
    out = []
    style = PARAMS.annotators[0]
    for f in dataclasses.fields(AnnotatorStyle):
        if f.name in ("name", "weight"):
            continue
        v = getattr(style, f.name)
        new = {"trail_preference": 0.0, "other_side_prob": 1.0}.get(
            f.name, min(v * 1.8 + 0.05, 1.0) if f.name in ("corner_cut", "distance_guess_sd") else v * 1.8 + 0.1)
        out.append((f"annotators[0].{f.name}", dataclasses.replace(
            PARAMS, annotators=(dataclasses.replace(style, **{f.name: new}),))))
    out.append(("annotators[].weight", dataclasses.replace(
        PARAMS, annotators=(dataclasses.replace(style, weight=1.0), dataclasses.replace(DEFAULT_STYLES[2], weight=3.0)))))
    for f in dataclasses.fields(AnnotatorStyle):
        if f.name in ("name", "weight", "distance_guess_sd"):
            continue  # the operator aims exactly at the horizon
        v = getattr(OPERATOR_STYLE, f.name)
        new = {"trail_preference": 0.0, "other_side_prob": 1.0, "corner_cut": min(v * 1.8 + 0.05, 1.0)}.get(
            f.name, v * 1.8 + 0.1)
        out.append((f"operator.{f.name}", dataclasses.replace(
            PARAMS, operator=dataclasses.replace(OPERATOR_STYLE, **{f.name: new}))))
    for f in dataclasses.fields(RobotConfig):
        v = getattr(PARAMS.robot, f.name)
        new = v + 2 if isinstance(v, int) else v * 1.5 + 0.05
        if f.name == "max_speed_mps":
            new = 1.0  # below the cruise speed, so it binds
        out.append((f"robot.{f.name}", dataclasses.replace(PARAMS, robot=dataclasses.replace(PARAMS.robot,
                                                                                             **{f.name: new}))))
    for name, new in (("crossers", 0), ("trail_obstacles_per_100m", 0.0), ("trail_meander_m", 1.0),
                      ("trail_wavelength_m", (40.0, 60.0)), ("lookahead_s", 2.5), ("ugv_speed_mps", 0.9),
                      ("guide_clearance_m", 0.9), ("trail_width_m", 1.6)):
        out.append((name, dataclasses.replace(PARAMS, **{name: new})))
    return out


@pytest.fixture(scope="module")
def base_digest(tmp_path_factory: pytest.TempPathFactory) -> str:
    return _digest(generate_flight(tmp_path_factory.mktemp("params") / "base", PARAMS))


@pytest.mark.parametrize(("name", "cfg"), _changes(), ids=[n for n, _ in _changes()])
def test_every_parameter_reaches_the_output(name: str, cfg: SyntheticConfig, base_digest: str,
                                            tmp_path: Path) -> None:
    """Changing any one knob of the annotators, the operator, the robot or the trail changes
    the PathGuides or the drive (one test per knob, so they spread over the workers)."""
    assert _digest(generate_flight(tmp_path / "c", cfg)) != base_digest, f"changing {name} changed nothing"


# ----------------------------------------------------------------------------- drawing
def test_people_draw_round_a_rock_and_sometimes_the_other_way() -> None:
    """With the trail blocked by a rock, a person's PathGuide goes round it without touching
    it; with other_side_prob 0 always on the side the route leans to, with 1 on the other."""
    mask = np.zeros((120, 300), np.uint8)
    import cv2

    cv2.circle(mask, (150, 64), 12, 6, -1)  # a rock just below the straight line
    start, target = np.array([20.0, 60.0]), np.array([280.0, 60.0])
    sides = {}
    for prob in (0.0, 1.0):
        style = AnnotatorStyle("t", 1.0, click_spacing_m=1.0, tremor_m=0.0, corner_cut=0.1,
                               trail_preference=0.0, endpoint_slop_m=0.0, other_side_prob=prob)
        g = draw_guide(mask, start, target, style, np.random.default_rng(1), px_per_m=25.0, clearance_px=10.0)
        assert on_background(g, mask)
        mid = g[np.argmin(np.abs(g[:, 0] - 150))]
        sides[prob] = np.sign(mid[1] - 64)
    assert sides[0.0] == -1 and sides[1.0] == 1  # above (leaning side), then below
