"""The ``closed_loop`` stage of `udav run` on the tiny demo (the run-contract fixture's run):
every test query driven for every headline method in both modes, the report's table and
figure, `udav tables --table closedloop`, and the config's one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from pipeline.cli import main
from pipeline.commands.demo import demo_config_path
from pipeline.config import load_run_config
from pipeline.run import build_stages
from scenes.errors import ConfigError
from synthetic.closed_loop import STATUSES
from synthetic.truth import read_ground_truth


def _config(path: Path, closed_loop: object) -> Path:
    """demo-tiny with its ``closed_loop`` section replaced."""
    cfg = yaml.safe_load(demo_config_path("demo-tiny").read_text())
    cfg["closed_loop"] = closed_loop
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def _records(run: Path) -> list[dict]:
    return [json.loads(ln) for f in sorted((run / "closed_loop").glob("*.jsonl")) for ln in f.read_text().splitlines()]


def test_every_test_query_is_driven_by_every_headline_method_in_both_modes(tiny_run: Path) -> None:
    recs = _records(tiny_run)
    queries = [json.loads(ln)["query_id"] for ln in (tiny_run / "split" / "references_pathguide.jsonl")
               .read_text().splitlines()][:5]  # demo-tiny drives the first 5 (closed_loop.max_queries)
    methods = ["human", "astar", "astar_medoid_k4", "astar_udav_tau0.05"]
    keys = [(r["query_id"], r["method"], r["mode"]) for r in recs]
    assert len(keys) == len(set(keys))
    assert set(keys) == {(q, m, mode) for q in queries for m in methods for mode in ("open", "replan")}
    assert {r["status"] for r in recs} <= set(STATUSES)
    assert all(r["reason"] for r in recs)
    assert all(r["metrics"]["replans"] >= 1 for r in recs if r["mode"] == "replan" and r["status"] != "invalid"
               and r["metrics"]["duration_s"] > 5.0)  # replanned every 5 s
    assert all(r["metrics"]["replans"] == 0 for r in recs if r["mode"] == "open")
    assert any(r["reconsidered"] is True for r in recs if r["method"] == "astar_udav_tau0.05")
    # the track starts at the UGV's true position, in the query frame's pixels
    truth = read_ground_truth(tiny_run / "data" / "flights" / "S1")
    for r in recs:
        assert r["track_px"][0] == pytest.approx(truth.ugv_xy[r["frame_id"]], abs=0.01)


def test_the_report_and_udav_tables_give_the_same_closed_loop_table(tiny_run: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    report = (tiny_run / "report.md").read_text()
    assert "Closed loop: the paths driven" in report and "closed_loop_tracks.png" in report
    assert (tiny_run / "report" / "figures" / "closed_loop_tracks.png").stat().st_size > 10_000
    ours = (tiny_run / "report" / "tables" / "closedloop.csv").read_text()
    assert main(["tables", "--table", "closedloop", "--scores", str(tiny_run / "closed_loop"),
                 "--out", str(tmp_path / "t"), "--n-boot", "2000"]) == 0
    theirs = (tmp_path / "t" / "closedloop.csv").read_text()
    rows = [ln for ln in ours.splitlines() if not ln.startswith("#")]
    assert rows == [ln for ln in theirs.splitlines() if not ln.startswith("#")]
    assert len(rows) == 1 + 8  # header, 4 methods x 2 modes on one flight
    assert all(r.split(",")[3] == "5" for r in rows[1:])  # n: the 5 queries driven
    assert any("Run: config hash" in ln for ln in theirs.splitlines())  # the run's manifest
    assert "McNemar" in theirs


def test_closed_loop_config_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="closed_loop.modes"):
        load_run_config(_config(tmp_path / "bad.yaml", {"modes": ["drive"]}))
    with pytest.raises(ConfigError, match="closed_loop.goal_radius_m"):
        load_run_config(_config(tmp_path / "bad.yaml", {"goal_radius_m": -1}))
    with pytest.raises(ConfigError, match="closed_loop.workers"):
        load_run_config(_config(tmp_path / "bad.yaml", {"workers": 0}))
    off = load_run_config(_config(tmp_path / "off.yaml", False))
    assert "closed_loop" not in [s.name for s in build_stages(off)]
    assert "closed_loop" in [s.name for s in build_stages(load_run_config(demo_config_path("demo-tiny")))]


def test_an_unknown_method_is_refused_with_the_choice(tiny_run: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    cfg = _config(tmp_path / "c.yaml", {"methods": ["qwen_det"], "workers": 1, "max_queries": 5})
    assert main(["run", str(cfg), "--out", str(run), "--only", "closed_loop"]) != 0
    out = capsys.readouterr()
    assert "qwen_det" in out.out + out.err and "closed_loop.methods" in out.out + out.err


def test_two_workers_give_the_records_of_one(tiny_run: Path, tmp_path: Path) -> None:
    """Queries executed in forked workers: the same records, in the same order, as serially."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    cfg = _config(tmp_path / "w.yaml", {"workers": 2, "max_queries": 5})
    assert main(["run", str(cfg), "--out", str(run), "--only", "closed_loop"]) == 0
    a = (tiny_run / "closed_loop" / "S1.jsonl").read_text()
    b = (run / "closed_loop" / "S1.jsonl").read_text()
    assert a == b


def test_auto_methods_are_the_headline_rows_and_only_planners_with_a_view_replan() -> None:
    from pipeline.closed_loop import ClosedLoopStage, loop_methods, replannable

    present = {"human", "astar", "astar_medoid_k5", "astar_udav_tau0.52", "astar_udav_tau0.10", "qwen_det",
               "qwen_medoid_k5", "qwen_udav_tau0.60"}
    headline = ["human", "astar", "qwen_det", "qwen_medoid_k5", "astar_medoid_k5", "astar_udav_tau0.52",
                "qwen_udav_tau0.60"]
    assert loop_methods(ClosedLoopStage(), present, headline) == headline  # VLM rows too, when planned
    assert [m for m in headline if replannable(m)] == ["human", "astar", "astar_medoid_k5", "astar_udav_tau0.52"]
    with pytest.raises(ConfigError, match="closed_loop.methods"):
        loop_methods(ClosedLoopStage(methods=["qwen_det", "nope"]), present, headline)


def test_each_record_carries_its_provenance(tiny_run: Path) -> None:
    recs = _records(tiny_run)
    preds = {}
    for f in (tiny_run / "plan_astar").glob("*.jsonl"):
        for ln in f.read_text().splitlines():
            r = json.loads(ln)
            preds[(r["query_id"], r["method"])] = r["producer"]["hash"]
    for r in recs:
        p = r["provenance"]
        assert p["world"] == "S1" and p["robot"]["body_radius_m"] > 0
        assert (p["perception"] is None) == (r["mode"] == "open")
        if r["method"] == "astar":
            assert p["prediction_producer"] == preds[(r["query_id"], "astar")]


def test_view_probabilities_are_valid_from_float16_storage_and_see_the_agents() -> None:
    """The world's probabilities are kept as float16, which rounds a little past 1: the view's
    are clipped and renormalised; an agent standing where the world has background is its class."""
    from types import SimpleNamespace

    import numpy as np

    from pipeline.closed_loop import ViewPerception

    world_mask = np.zeros((20, 30), np.uint8)
    probs = np.zeros((9, 20, 30), np.float16)
    probs[0] = np.float16(1.0004)  # what float16 makes of 0.9999 + rounding
    mask = world_mask[2:12, 5:25].copy()
    mask[3:5, 4:6] = 4  # a person
    view = SimpleNamespace(mask=mask, x0=5, y0=2)
    p = ViewPerception(SimpleNamespace(mask=world_mask), 9, probs)(view)
    assert p.shape == (9, 10, 20) and (p >= 0).all() and (p <= 1).all()
    assert np.allclose(p.sum(axis=0), 1.0)
    assert (p[4, 3:5, 4:6] == 1).all() and (p[0, 3:5, 4:6] == 0).all()
    truth = ViewPerception(SimpleNamespace(mask=world_mask), 9, None)(view)
    assert (truth.argmax(axis=0) == mask).all()


def test_vlm_rows_are_driven_and_replanned_through_the_backend(tiny_run: Path, tmp_path: Path) -> None:
    """With a VLM backend (here a scripted OpenAI-compatible server that answers the straight
    line of each prompt), the VLM's records are driven open loop, and in replanning the same
    model is asked again on the current view's picture."""
    import shutil

    from tests.vlm._server import ScriptedServer

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    with ScriptedServer(lifetime_s=600) as srv:
        cfg = yaml.safe_load(demo_config_path("demo-tiny").read_text())
        cfg["planners"]["vlm"] = {"backend": "openai", "modes": ["deterministic"],
                                  "config": {"openai": {"model": "qwen-test", "base_urls": [srv.url],
                                                        "backoff_s": 0.01},
                                             "sampler": {"max_pixels": 200_000}}}
        cfg["closed_loop"] = {"workers": 2, "max_queries": 2, "methods": ["human", "qwen_det"]}
        path = tmp_path / "vlm.yaml"
        path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        assert main(["run", str(path), "--out", str(run)]) == 0
        assert srv.violations == []
        n_requests = len(srv.requests)
    recs = [r for r in _records(run) if r["method"] == "qwen_det"]
    assert sorted(r["mode"] for r in recs) == ["open", "open", "replan", "replan"]
    replanned = [r for r in recs if r["mode"] == "replan"]
    assert sum(r["metrics"]["replans"] for r in replanned) >= 1
    views = sorted((run / "closed_loop" / "vlm" / "views").glob("*.png"))
    assert len(views) == sum(r["metrics"]["replans"] + sum(e["kind"] == "replan_failed" for e in r["events"])
                             for r in replanned)
    assert n_requests >= 2 + len(views)  # the plan stage's two queries, then one request per view
