"""The closed-loop executor (synthetic/closed_loop.py) on the session's tiny sample flight.

Paths are executed by the world's own controller from the UGV's true pose at a frame: a
path through a rock is caught (the safety layer intervenes, or without it the UGV hits the
rock), the path the UGV really drove reaches its end, a path leaving the frame is invalid
with a reason, the same seed repeats bit for bit, and the controller's settings matter.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from scenes.errors import DataFormatError
from synthetic.closed_loop import ClosedLoop, LoopConfig, LoopWorld, execute_path, with_robot


@pytest.fixture(scope="module")
def world(sample_flight: Path) -> LoopWorld:
    return LoopWorld(sample_flight)


def _driven(world: LoopWorld, i: int, j: int) -> tuple[str, np.ndarray]:
    """(frame id of i, the UGV's true world positions from frame i to frame j)."""
    ids = world.truth.frame_ids
    return ids[i], np.stack([world.truth.ugv_world[f] for f in ids[i:j + 1]])


def _rock_ahead(world: LoopWorld, start: np.ndarray, heading: float) -> np.ndarray:
    """The centre of the nearest lethal blob 3-12 m ahead of the UGV (within 60 degrees)."""
    n, lab, stats, cents = cv2.connectedComponentsWithStats((world.mask != 0).astype(np.uint8))
    k = world.px_per_m
    best, best_d = None, np.inf
    for c in range(1, n):
        if stats[c, cv2.CC_STAT_AREA] < 0.2 * k * k:
            continue
        v = cents[c] - start
        d = float(np.hypot(*v))
        ang = abs((np.arctan2(v[1], v[0]) - heading + np.pi) % (2 * np.pi) - np.pi)
        if 3 * k < d < 12 * k and ang < np.radians(60) and d < best_d and lab[int(cents[c][1]), int(cents[c][0])] == c:
            best, best_d = cents[c], d
    assert best is not None, "no rock ahead of the UGV in the sample world"
    return np.asarray(best, dtype=np.float64)


def _through_rock(world: LoopWorld) -> tuple[np.ndarray, float, float, np.ndarray, np.ndarray]:
    for fid in world.truth.frame_ids:
        start, heading, t0 = world.start_of(fid)
        try:
            rock = _rock_ahead(world, start, heading)
        except AssertionError:
            continue
        beyond = rock + (rock - start) * 0.6
        route = np.linspace(start, beyond, 40)
        if world.inside(route).all():
            return start, heading, t0, route, beyond
    pytest.fail("no frame with a rock ahead of the UGV")


def test_a_path_through_a_rock_gets_an_intervention_or_a_collision(world: LoopWorld) -> None:
    start, heading, t0, route, beyond = _through_rock(world)
    safe = ClosedLoop(world, start, heading, t0, route, beyond, LoopConfig(), key="rock").run()
    assert safe.metrics["interventions"] + safe.metrics["collisions"] >= 1, safe.metrics
    assert safe.metrics["interventions"] >= 1  # the safety layer overrode a step at the rock
    assert any(e["kind"] == "intervention" for e in safe.events)
    bare = ClosedLoop(world, start, heading, t0, route, beyond, LoopConfig(safety=False), key="rock").run()
    assert bare.metrics["interventions"] == 0
    assert bare.metrics["collisions_static"] >= 1 and bare.metrics["min_clearance_m"] < 0  # drove into it
    assert bare.metrics["min_clearance_m"] < safe.metrics["min_clearance_m"]


def test_the_route_the_ugv_drove_reaches_its_target(world: LoopWorld) -> None:
    fid, route = _driven(world, 4, 14)
    start, heading, t0 = world.start_of(fid)
    ex = ClosedLoop(world, start, heading, t0, route, route[-1], LoopConfig(), key="drove").run()
    assert ex.status == "reached" and ex.success and ex.metrics["success"], (ex.status, ex.reason)
    assert "within" in ex.reason
    m = ex.metrics
    assert m["time_to_goal_s"] == pytest.approx(ex.times[-1] - ex.times[0])
    d0 = np.hypot(*(route[-1] - start)) / world.px_per_m
    assert m["progress"] >= 1 - LoopConfig().goal_radius_m / d0 - 1e-3  # stopped inside the goal circle
    assert 0.9 < m["length_ratio"] < 1.5 and m["collisions"] == 0
    d_end = np.hypot(*(ex.track[-1] - route[-1])) / world.px_per_m
    assert d_end <= LoopConfig().goal_radius_m + 1e-9


def test_a_path_that_leaves_the_frame_is_invalid_with_a_reason(world: LoopWorld, sample_flight: Path) -> None:
    fid = world.truth.frame_ids[4]
    w, h = world.cfg.width, world.cfg.height
    wp = np.array([[w / 2, h / 2], [w + 40.0, h / 2]])
    ex = execute_path(world, fid, (w, h), wp, wp[-1], LoopConfig(), key="out")
    assert ex.status == "invalid" and not ex.success
    assert "leaves the frame" in ex.reason and "waypoint 1" in ex.reason and fid in ex.reason
    assert ex.metrics["success"] is False
    none = execute_path(world, fid, (w, h), None, wp[0], LoopConfig(), key="none", no_path_reason="unreachable: x")
    assert none.status == "invalid" and none.reason == "unreachable: x"


def test_the_same_seed_gives_identical_results_and_another_seed_other_noise(world: LoopWorld) -> None:
    fid, route = _driven(world, 2, 12)
    start, heading, t0 = world.start_of(fid)

    def run(seed: int, key: str = "q") -> ClosedLoop:
        return ClosedLoop(world, start, heading, t0, route, route[-1], LoopConfig(seed=seed), key=key).run()

    a, b = run(0), run(0)
    assert np.array_equal(a.track, b.track) and a.metrics == b.metrics and a.events == b.events
    c = run(1)
    assert not np.array_equal(a.track[: len(c.track)], c.track[: len(a.track)])  # slip and heading noise


def test_a_change_in_the_controller_changes_the_outcome(world: LoopWorld) -> None:
    fid, route = _driven(world, 2, 12)
    start, heading, t0 = world.start_of(fid)
    base = ClosedLoop(world, start, heading, t0, route, route[-1], LoopConfig(), key="c").run()
    slow = with_robot(world, max_speed_mps=0.5)
    late = ClosedLoop(slow, start, heading, t0, route, route[-1], LoopConfig(), key="c").run()
    assert base.status == "reached"
    assert late.status != "reached" or late.metrics["time_to_goal_s"] > 1.5 * base.metrics["time_to_goal_s"]
    assert world.robot.max_speed_mps != 0.5  # the copy left the world alone


def test_replanning_calls_the_method_and_keeps_the_route_when_it_fails(world: LoopWorld) -> None:
    fid, route = _driven(world, 2, 16)
    start, heading, t0 = world.start_of(fid)
    seen = []

    def straight(view):  # noqa: ANN001, ANN202
        seen.append(view)
        assert view.mask.shape == view.rgb.shape[:2]
        assert np.allclose(view.to_world(view.start_xy), view.to_world(view.start_xy))
        return np.linspace(view.start_xy, view.target_xy, 8), ""

    cfg = LoopConfig(mode="replan", replan_every_s=2.0)
    ex = ClosedLoop(world, start, heading, t0, route, route[-1], cfg, key="r", replan=straight).run()
    assert seen and ex.metrics["replans"] == len(seen) == len(ex.routes) - 1
    v = seen[0]
    assert np.allclose(v.to_world(v.target_xy), route[-1])
    assert v.t == pytest.approx(t0 + 2.0)

    def refuse(view):  # noqa: ANN001, ANN202
        return None, "unreachable: the view is blocked"

    kept = ClosedLoop(world, start, heading, t0, route, route[-1], cfg, key="r", replan=refuse).run()
    failed = [e for e in kept.events if e["kind"] == "replan_failed"]
    assert failed and failed[0]["reason"] == "unreachable: the view is blocked"
    assert len(kept.routes) == 1 and kept.status == "reached"  # the method's first route was kept


def test_a_world_that_no_longer_matches_its_flight_is_refused(sample_flight: Path, tmp_path: Path) -> None:
    copy = tmp_path / "f"
    shutil.copytree(sample_flight, copy)
    mask = cv2.imread(str(copy / "ground_truth" / "world_mask.png"), cv2.IMREAD_UNCHANGED)
    mask[:5, :5] = 3
    cv2.imwrite(str(copy / "ground_truth" / "world_mask.png"), mask)
    with pytest.raises(DataFormatError, match="another version"):
        LoopWorld(copy)


def test_bad_loop_settings_name_the_key() -> None:
    from scenes.errors import ConfigError

    with pytest.raises(ConfigError, match="mode"):
        LoopConfig(mode="closed")
    with pytest.raises(ConfigError, match="goal_radius_m"):
        LoopConfig(goal_radius_m=0)


def test_the_point_sampler_gives_the_distance_field_s_bilinear_values() -> None:
    """The executor's fast sampler against scipy's ``map_coordinates`` (order 1, nearest),
    inside, on and beyond the edges."""
    from synthetic.closed_loop import PointSampler
    from synthetic.guides import sample_field

    rng = np.random.default_rng(3)
    field = rng.random((37, 53)).astype(np.float32)
    xy = np.column_stack([rng.uniform(-4, 57, 500), rng.uniform(-4, 41, 500)])
    xy[:4] = [[0, 0], [52, 36], [52.0, 0.0], [0.0, 36.0]]
    ps = PointSampler(field)
    ours = np.concatenate([ps(field, xy[i:i + 2]) for i in range(0, 500, 2)])
    assert np.allclose(ours, sample_field(field, xy), atol=1e-6, rtol=0)
    other = field.copy()
    assert np.array_equal(ps(other, xy[:3]), sample_field(other, xy[:3]))  # another field: scipy's own
