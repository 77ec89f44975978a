"""Traversability known answers on hand-made masks, and on the synthetic sample flight."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest

from costmaps.config import CostConfig
from eval import figures as F
from eval import tables as T
from eval.scoring import ScoreConfig, score_files
from eval.traversability import (
    TRAV_COLUMNS,
    FrameField,
    TraversabilityConfig,
    add_traversability,
    load_fields,
    route_set_scores,
    route_sets_from_references,
    score_on_field,
    score_rows,
)
from pipeline.cli import main
from scenes.errors import ConfigError
from scenes.records import PredictionRecord, write_predictions, write_references

ROCK = CostConfig().classes.index("rock")
BARRIER = CostConfig().classes.index("barrier")


@pytest.fixture()
def rock_field() -> FrameField:
    mask = np.zeros((100, 200), np.uint8)
    mask[40:60, 80:100] = ROCK  # a 20 x 20 px lethal square, pixel centres x 80..99, y 40..59
    return FrameField.from_mask(mask, gsd_m=0.05)


@pytest.mark.parametrize("step", [0.5, 1.0, 2.0])
def test_collision_fraction_of_a_square(rock_field: FrameField, step: float) -> None:
    path = np.array([[10.0, 50.0], [190.0, 50.0]])
    s = score_on_field([path], rock_field, TraversabilityConfig(step_px=step)).iloc[0]
    # inside = x in [79.5, 99.5] -> 20 px of 180
    assert s.collision_frac == pytest.approx(20 / 180, abs=step / 180)
    assert s.first_collision_px == pytest.approx(70.0, abs=step)
    assert s.min_clearance_px == 0.0 and s.feasible == 0.0
    assert s.traversal_cost == pytest.approx(160.0, abs=step)  # background cost 1 x free length


@pytest.mark.parametrize("offset", [3.0, 8.0, 25.0])
def test_clearance_beside_a_wall_equals_offset(offset: float) -> None:
    mask = np.zeros((100, 200), np.uint8)
    mask[:, :20] = BARRIER  # wall pixel centres x 0..19
    field = FrameField.from_mask(mask, gsd_m=0.1)
    path = np.array([[19.0 + offset, 5.0], [19.0 + offset, 95.0]])
    s = score_on_field([path], field).iloc[0]
    assert s.min_clearance_px == pytest.approx(offset) and s.mean_clearance_px == pytest.approx(offset)
    assert s.min_clearance_m == pytest.approx(offset * 0.1)
    assert s.collision_frac == 0.0 and np.isnan(s.first_collision_px) and s.feasible == 1.0
    tight = TraversabilityConfig(robot_radius_m=offset * 0.1 + 0.05)
    assert score_on_field([path], field, tight).iloc[0].feasible == 0.0
    with pytest.raises(ConfigError, match="ground sample distance"):
        score_on_field([path], FrameField.from_mask(mask), tight)


def test_turns_ratio_inside_and_vectorised_rows(rock_field: FrameField) -> None:
    l_path = np.array([[10.0, 10.0], [50.0, 10.0], [50.0, 50.0]])
    out = np.array([[150.0, 20.0], [260.0, 20.0]])  # leaves the 200 px frame
    df = score_on_field([l_path, out], rock_field, TraversabilityConfig(turn_m=17))
    assert df.sharpest_turn_deg[0] == pytest.approx(90.0, abs=1e-6)  # corner is sample 8 of 17
    assert df.mean_curvature_deg_per_px[0] == pytest.approx(90.0 / 80.0)
    # with 16 samples the corner falls between samples: two 45-degree turns, same total turning
    cut = score_on_field([l_path], rock_field).iloc[0]
    assert cut.sharpest_turn_deg == pytest.approx(45.0) and cut.mean_curvature_deg_per_px == pytest.approx(90 / 80)
    assert df.straight_ratio[0] == pytest.approx(80 / np.hypot(40, 40))
    assert df.inside_frac[1] == pytest.approx(50 / 110, abs=0.02) and df.feasible[1] == 0.0
    rows = score_rows([l_path, None, out], [("F", "a"), ("F", "a"), ("F", "zzz")], {("F", "a"): rock_field})
    assert list(rows.columns) == list(TRAV_COLUMNS)
    assert rows.mask_source.tolist() == ["labels", "none", "none"]
    assert rows.collision_frac[0] == df.collision_frac[0] and np.isnan(rows.collision_frac[2])


def test_no_lethal_frame_has_infinite_clearance() -> None:
    field = FrameField.from_mask(np.zeros((20, 20), np.uint8))
    s = score_on_field([np.array([[2.0, 2.0], [15.0, 15.0]])], field).iloc[0]
    assert np.isinf(s.min_clearance_px) and s.feasible == 1.0


def test_route_set_takes_the_nearest_acceptable_route() -> None:
    a = np.array([[0.0, 0.0], [100.0, 0.0]])
    routes = [("r1", a + [0, 30.0]), ("r2", a + [0, 4.0])]
    rs = route_set_scores([a, None], [routes, routes])
    assert rs.ade_routeset[0] == pytest.approx(4.0) and rs.nearest_route[0] == "r2"
    assert rs.n_routes.tolist() == [2, 2] and np.isnan(rs.ade_routeset[1])


def test_scored_run_gets_columns_and_tables_get_extras(tmp_path: Path, rock_field: FrameField) -> None:
    from scenes.records import ReferenceRecord

    refs = [ReferenceRecord(f"F/a/{i}", "F", "a", "pathguide", np.array([[10.0, 20.0 + i], [190.0, 20.0 + i]]))
            for i in (1, 2)]
    refs.append(ReferenceRecord("F/a/3", "F", "a", "pathguide", np.array([[10.0, 90.0], [190.0, 21.0]])))
    preds = [PredictionRecord("F/a/1", "thru", "ok", None, np.array([[10.0, 20.0], [95.0, 50.0], [190.0, 21.0]])),
             PredictionRecord("F/a/2", "thru", "ok", None, np.array([[10.0, 22.0], [190.0, 22.0]])),
             PredictionRecord("F/a/3", "thru", "invalid", "bad", None)]
    write_references(tmp_path / "r.jsonl", refs)
    write_predictions(tmp_path / "p.jsonl", preds)
    run = score_files([tmp_path / "p.jsonl"], tmp_path / "r.jsonl", ScoreConfig())
    sets = route_sets_from_references(refs, target_tol_px=2.0)
    assert [rid for rid, _ in sets["F/a/1"]] == ["F/a/1", "F/a/2", "F/a/3"]
    out = add_traversability(run, {("F", "a"): rock_field}, route_sets=sets)
    df = out.per_query
    assert df.feasible.tolist()[:2] == [0.0, 1.0] and np.isnan(df.feasible[2])
    assert df.ade_routeset[0] <= df.ade[0]
    ctx = T.TableContext(m=16)
    t = T.planner_table(df, {"thru": "Through"}, ctx, extra=["feasible", "min_clearance_px"])
    assert t.columns[-2].header == "Feasible" and t.rows[0][-2] == pytest.approx(50.0)
    assert len(T.planner_table(df, {"thru": "Through"}, ctx).columns) == 7  # off by default
    tt = T.traversability_table(df, ctx)
    assert tt.rows[0][3] == pytest.approx(50.0) and "ADE route set" in tt.to_markdown()


def test_clearance_figure(tmp_path: Path, rock_field: FrameField) -> None:
    out = F.plot_clearance_paths(tmp_path / "c.png", rock_field,
                                 {"through": np.array([[10.0, 50.0], [190.0, 50.0]]),
                                  "around": np.array([[10.0, 50.0], [90.0, 20.0], [190.0, 50.0]])})
    img = mpimg.imread(out)
    assert out.stat().st_size > 5000 and img.shape[0] > 150 and img.shape[1] > 300


def test_sample_flight_pathguides_are_feasible(sample_flight: Path, tmp_path: Path) -> None:
    from scenes.flight import read_flight

    flight = sample_flight
    fd = read_flight(flight)
    refs = fd.references()
    preds = [PredictionRecord(r.query_id, "human", "ok", None, r.waypoints) for r in refs]
    preds += [PredictionRecord(r.query_id, "straight", "ok", None, r.waypoints[[0, -1]]) for r in refs]
    write_references(tmp_path / "r.jsonl", refs)
    write_predictions(tmp_path / "p.jsonl", preds)
    truth = Path(flight) / "ground_truth" / "masks"
    frames = [(r.flight, r.frame_id) for r in refs]
    fields, notes = load_fields(frames, masks_dir=truth, mask_source="truth")
    assert len(fields) == len(set(frames)) and "from truth" in notes[0]
    # a path through the widest free disc of the true mask is feasible
    f0 = next(iter(fields.values()))
    h, w = f0.shape
    yy, xx = np.mgrid[0:h, 0:w]
    room = np.minimum(f0.clearance_px, np.minimum.reduce([xx, yy, w - 1 - xx, h - 1 - yy]))
    r, c = np.unravel_index(np.argmax(room), f0.shape)
    d = float(room[r, c])
    assert d > 4
    free_path = np.array([[c - d / 2, r], [c + d / 2, r]], float)
    assert score_on_field([free_path], f0).iloc[0].feasible == 1.0
    # the human PathGuides are drawn clear of obstacles: feasible for a 0.4 m robot
    out = tmp_path / "scores"
    assert main(["score", "--predictions", str(tmp_path / "p.jsonl"), "--references", str(tmp_path / "r.jsonl"),
                 "--out", str(out), "--masks", str(truth), "--mask-source", "truth",
                 "--flight", str(flight), "--robot-radius-m", "0.4"]) == 0
    df = pd.read_csv(out / "per_query.csv")
    human = df[df.method == "human"]
    assert (human.feasible == 1.0).all() and (human.collision_frac == 0).all()
    md = (out / "summary_traversability.md").read_text()
    assert "| human |" in md and "| straight |" in md and "Feasible" in md

