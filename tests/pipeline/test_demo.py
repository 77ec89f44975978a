"""End to end: the shrunken demo config through the real CLI, bad configs, backend failures.

The tiny demo (24 frames of 480x270, a narrow 4-epoch SegFormer) runs every stage of
`udav run` for real: registration, executed tracks, segmentation training, cost maps,
A*, classical UDAV, scoring and the report (``tiny_run``, tests/pipeline/conftest.py).
Reruns, mutations and kills: tests/pipeline/test_run_contract.py.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.commands.demo import demo_config_path
from scenes.io import read_json
from vlm.adapters import DEFAULT_ADAPTER, get_adapter

pytestmark = pytest.mark.slow

def test_tiny_demo_writes_report_from_its_own_outputs(tiny_run: Path) -> None:
    assert (tiny_run / "report.md").is_file() and (tiny_run / "report.html").is_file()
    html = (tiny_run / "report.html").read_text()
    assert "data:image/png;base64," in html  # figures embedded: the file stands alone
    phys = pd.read_csv(tiny_run / "report" / "tables" / "actual_ugv_comparison.csv", comment="#")
    sources = set(phys["Path compared with actual UGV"])
    assert {"Human (PathGuide 1)", "SegFormer + A*", "Classical UDAV (τ=0.05)"} <= sources
    # the numbers come from this run's score folder, not from anywhere else
    pq = pd.read_csv(tiny_run / "score" / "executed" / "per_query.csv")
    human = pq[(pq["method"] == "human") & pq["scored"]]
    row = phys[phys["Path compared with actual UGV"] == "Human (PathGuide 1)"].iloc[0]
    assert row["ADE (px) mean"] == pytest.approx(human["ade"].mean(), abs=0.01)
    manifest = read_json(tiny_run / "manifest.json")
    assert manifest["config"]["name"] == "demo-tiny" and "torch" in manifest["versions"]
    stages = {s["name"]: s["status"] for s in read_json(tiny_run / "stages.json")}
    assert all(v == "done" for v in stages.values()), stages
    # "Qwen rows need a backend" is said plainly, with the line that adds them: the adapter's
    # serve line, the one the README gives (same checkpoint and processor limits)
    serve = get_adapter(DEFAULT_ADAPTER).serve_command()
    assert serve in (tiny_run / "report.md").read_text()
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert serve.replace("--mm-processor-kwargs", "\\\n     --mm-processor-kwargs") in readme


def test_rerun_skips_everything_and_dry_run_explains(tiny_run: Path, capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    assert main(["demo", "--config", "demo-tiny", "--out", str(tiny_run), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("up to date") == 12 and "[run " not in out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_every_planner_plans_for_real(tiny_run: Path) -> None:
    """The CI demo exercises A* and classical UDAV on cost maps that leave the ground
    traversable: every query of every planner ends ok (the 10 test queries of 2 frames)."""
    astar = read_json(tiny_run / "plan_astar" / "_stage.json")["summary"]["astar/S1"]
    human = read_json(tiny_run / "plan_human" / "_stage.json")["summary"]["human"]
    assert astar["status"] == {"astar": {"ok": 10}} and human["records"] == 10
    cudav = read_json(tiny_run / "plan_cudav" / "_stage.json")["summary"]["S1"]
    assert set(cudav["status"]) == {"astar_medoid_k4", "astar_udav_tau0.02", "astar_udav_tau0.05",
                                    "astar_udav_tau0.10"}
    assert all(c == {"ok": 10} for c in cudav["status"].values()), cudav["status"]
    assert 0 < cudav["reconsidered"]["astar_udav_tau0.02"] <= 10
    pq = pd.read_csv(tiny_run / "score" / "executed" / "per_query.csv")
    assert pq.loc[pq["method"] == "astar", "scored"].all()


def test_bad_configs_give_one_clear_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    typo = tmp_path / "typo.yaml"
    typo.write_text(demo_config_path("demo-tiny").read_text().replace("planners:", "planers:"))
    assert main(["run", str(typo)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "planers" in err[0] and "did you mean 'planners'" in err[0]
    missing = tmp_path / "missing.yaml"
    missing.write_text("flights:\n  - path: no_such_flight\n")
    assert main(["run", str(missing)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_flight" in err[0] and "does not exist" in err[0]


def test_vlm_backend_that_does_not_answer_fails_only_its_stage(tiny_run: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    cfg = tmp_path / "vlm.yaml"
    port = _free_port()  # nothing listens there
    cfg.write_text(demo_config_path("demo-tiny").read_text().replace(
        "planners:\n", "planners:\n  vlm:\n    backend: openai\n    modes: [deterministic]\n"
        f"    config: {{openai: {{base_urls: ['http://127.0.0.1:{port}/v1'], max_retries: 0, "
        "timeout_s: 2}}\n", 1))
    assert main(["run", str(cfg), "--out", str(run)]) == 1
    stages = {s["name"]: s for s in read_json(run / "stages.json")}
    assert stages["plan_vlm"]["status"] == "failed"
    assert stages["score"]["status"] == "done" and stages["report"]["status"] == "done"
    assert "127.0.0.1" in stages["plan_vlm"]["reason"]
    report = (run / "report.md").read_text()
    assert "The plan_vlm stage failed" in report and "SegFormer + A*" in report
    assert "stage plan_vlm failed" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_html_report_renders_in_headless_chromium(tiny_run: Path, tmp_path: Path) -> None:
    import numpy as np

    from scenes.images import read_rgb

    shot = tmp_path / "report.png"
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,3000",
                    f"--screenshot={shot}", (tiny_run / "report.html").as_uri()],
                   capture_output=True, timeout=120, check=False)
    img = read_rgb(shot)
    assert img.shape[:2] == (3000, 1200)
    # text and figures drawn: many distinct colours, not a blank page
    assert len(np.unique(img.reshape(-1, 3)[::97], axis=0)) > 50


def test_full_demo_has_two_terrains_and_20_pathguide_1_test_queries() -> None:
    """`make demo` (too slow for the suite) plans two flights of different terrain, like D1 and
    D2, whose test frames carry at least 20 PathGuide-1 queries (one per test frame)."""
    from pipeline.config import load_run_config

    cfg = load_run_config(demo_config_path("demo"))
    assert [f.name for f in cfg.flights] == ["D1", "D2"]
    opts = [f.synthetic.options for f in cfg.flights if f.synthetic is not None]
    assert len(opts) == 2 and opts[0] != opts[1]
    assert sum(f.n_test_frames or 0 for f in cfg.flights) >= 20
