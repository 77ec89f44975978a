"""End to end: the shrunken demo config through the real CLI, kill-and-resume, bad configs.

The tiny demo (24 frames of 480x270, a narrow 2-epoch SegFormer) runs every stage of
`udav run` for real: registration, executed tracks, segmentation training, cost maps,
A*, classical UDAV, scoring and the report.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.commands.demo import demo_config_path
from scenes.io import read_json

pytestmark = pytest.mark.slow

TABLES = ("actual_ugv_comparison.csv", "main_planner_comparison.csv")


def _tables(run: Path) -> dict[str, str]:
    return {t: "\n".join(ln for ln in (run / "report" / "tables" / t).read_text().splitlines()
                         if not ln.startswith("#")) for t in TABLES}


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "run"
    assert main(["demo", "--config", "demo-tiny", "--out", str(out)]) == 0
    return out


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
    # "Qwen rows need a backend" is said plainly, with the line that adds them
    assert "vllm serve" in (tiny_run / "report.md").read_text()


def test_rerun_skips_everything_and_dry_run_explains(tiny_run: Path, capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    assert main(["demo", "--config", "demo-tiny", "--out", str(tiny_run), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("up to date") >= 8 and "[run " not in out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


KILLER = textwrap.dedent("""
    import os, signal, sys
    import baselines.stochastic as st
    calls = {"n": 0}
    orig = st.StochasticAStarSampler.sample
    def sample(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == int(os.environ["KILL_AT"]):
            os.kill(os.getpid(), signal.SIGKILL)   # a real kill: no cleanup, no flush
        return orig(self, *a, **k)
    st.StochasticAStarSampler.sample = sample
    from pipeline.cli import main
    sys.exit(main(["demo", "--config", "demo-tiny", "--out", sys.argv[1]]))
""")


def test_killed_during_planning_resumes_to_identical_tables(tiny_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    for stage in ("plan_cudav", "score", "report"):
        shutil.rmtree(run / stage)
    env = {**os.environ, "KILL_AT": "10"}  # inside the second batch of 8 queries
    proc = subprocess.run([sys.executable, "-c", KILLER, str(run)], env=env, capture_output=True,
                          text=True, timeout=600, cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == -9, proc.stderr[-2000:]
    partial = (run / "plan_cudav" / "cudav_S1.jsonl").read_text().splitlines()
    assert 0 < len(partial) < 10 * 5  # the first batch was kept, the rest was lost with the kill
    assert not (run / "plan_cudav" / "_stage.json").exists()
    assert main(["demo", "--config", "demo-tiny", "--out", str(run)]) == 0
    assert _tables(run) == _tables(tiny_run)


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
    assert "The VLM stage failed" in report and "SegFormer + A*" in report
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
