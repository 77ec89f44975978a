"""The planner registry: a planner added with its module and one registration line gets its
stage, its config section, its records and its rows in the report of a real (tiny) run."""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.commands.demo import demo_config_path
from pipeline.config import load_run_config
from pipeline.planners.registry import register, specs, unregister
from pipeline.run import build_stages
from scenes.errors import ConfigError
from tests.pipeline.toy_planner import SPEC


@pytest.fixture
def toy() -> Iterator[None]:
    register(SPEC)  # the one registration line
    yield
    unregister(SPEC.name)


def test_shipped_planners_in_order() -> None:
    assert [s.stage for s in specs()] == ["plan_human", "plan_astar", "plan_cudav", "plan_vlm"]


def test_toy_planner_gets_a_stage_and_a_config_section(toy: None, tmp_path: Path) -> None:
    cfg = load_run_config(demo_config_path("demo-tiny"), out_dir=tmp_path / "run")
    assert cfg.planners.straight.n == 16  # default settings without a YAML section
    stages = {s.name: s for s in build_stages(cfg)}
    assert stages["plan_straight"].config == ("planners.straight",)
    assert "plan_straight" in stages["score"].soft_reads and "plan_straight" in stages["report"].soft_reads
    cfg_path = tmp_path / "off.yaml"
    cfg_path.write_text(demo_config_path("demo-tiny").read_text().replace(
        "planners:\n", "planners:\n  straight: false\n"))
    assert "plan_straight" not in {s.name for s in build_stages(load_run_config(cfg_path))}
    cfg_path.write_text(demo_config_path("demo-tiny").read_text().replace(
        "planners:\n", "planners:\n  straight: {nn: 3}\n"))
    with pytest.raises(ConfigError, match=r"planners\.straight\.nn.*did you mean 'planners\.straight\.n'"):
        load_run_config(cfg_path)


def test_toy_planner_rows_in_the_report_of_a_tiny_run(toy: None, tiny_run: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Registered into a finished tiny run, the toy planner's stage runs, then score and report
    (nothing else), and its rows are in the tables and the report; switched off, they go."""
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    capsys.readouterr()
    assert main(["demo", "--config", "demo-tiny", "--out", str(run)]) == 0
    lines = capsys.readouterr().out.splitlines()
    done = [ln.split()[1] for ln in lines if ln.startswith("[done]")]
    assert done == ["plan_straight", "closed_loop", "score", "report"]  # closed_loop drives its paths too
    # the spec's audit reaches the run log and the stage summary
    warn = "straight.jsonl: straight lines ignore the terrain (a floor for the other planners)"
    assert [ln.split(None, 2)[1:] for ln in lines if ln.startswith("[warn]")] == [["plan_straight", warn]]
    stages = {s["name"]: s for s in json.loads((run / "stages.json").read_text())}
    assert stages["plan_straight"]["status"] == "done"
    assert stages["plan_straight"]["summary"]["warnings"] == [warn]
    recs = [json.loads(ln) for ln in (run / "plan_straight" / "straight.jsonl").read_text().splitlines()]
    n_queries = sum(1 for _ in (run / "split" / "references_pathguide.jsonl").read_text().splitlines())
    assert len(recs) == n_queries and {r["method"] for r in recs} == {"straight"}
    tables = run / "report" / "tables"
    for stem, col in (("main_planner_comparison", "Method"),
                      ("actual_ugv_comparison", "Path compared with actual UGV"), ("closedloop", "Method")):
        with (tables / f"{stem}.csv").open() as fh:
            rows = list(csv.DictReader(ln for ln in fh if not ln.startswith("#")))
        assert "Straight line" in [r[col] for r in rows], (stem, rows)
    assert "Straight line" in (run / "report.md").read_text()
    # switched off: its stage is gone and so are its rows
    cfg_path = tmp_path / "off.yaml"
    cfg_path.write_text(demo_config_path("demo-tiny").read_text().replace(
        "planners:\n", "planners:\n  straight: false\n"))
    assert main(["run", str(cfg_path), "--out", str(run)]) == 0
    with (tables / "main_planner_comparison.csv").open() as fh:
        assert "Straight line" not in fh.read()
