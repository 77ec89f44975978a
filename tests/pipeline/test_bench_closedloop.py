"""`udav bench closedloop` on two tiny worlds (a smoke run of the benchmark's whole path):
worlds of two terrain kinds generated, planned, driven, and the table written with its
manifest; a rerun reuses the worlds and executions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.cli import main


def test_bench_closedloop_writes_the_table_over_the_worlds_and_resumes(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench"
    argv = ["bench", "closedloop", "--worlds", "2", "--tiny", "--frames", "24", "--modes", "open",
            "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    rows = json.loads((out / "closedloop.json").read_text())["rows"]
    assert {r["Dataset"] for r in rows} == {"meadow", "rocky", "Combined"}
    assert {r["Method"] for r in rows} == {"Human PathGuide", "A*", "Classical medoid (K=5)",
                                           "Classical UDAV (τ: median u_max)"}
    recs = [json.loads(ln) for f in sorted((out / "executions").glob("*.jsonl")) for ln in f.read_text().splitlines()]
    assert {r["terrain"] for r in recs} == {"meadow", "rocky"} and all(r["mode"] == "open" for r in recs)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["worlds"] == 2 and len(manifest["worlds"]) == 2
    notes = json.loads((out / "closedloop.json").read_text())["notes"]
    assert any("Run: config hash" in n for n in notes) and any("true classes" in n for n in notes)
    stamp = {p: p.stat().st_mtime_ns for p in (out / "worlds").rglob("scene.json")}
    before = (out / "executions" / "meadow-s0.jsonl").read_text()
    assert main(argv) == 0  # reused: same worlds, same executions
    assert {p: p.stat().st_mtime_ns for p in (out / "worlds").rglob("scene.json")} == stamp
    assert (out / "executions" / "meadow-s0.jsonl").read_text() == before
    argv[argv.index("--frames") + 1] = "26"  # other settings: the worlds and their executions are redone
    assert main(argv) == 0
    assert all(p.stat().st_mtime_ns != t for p, t in stamp.items())
    scene = json.loads((out / "worlds" / "meadow-s0" / "ground_truth" / "scene.json").read_text())
    assert scene["config"]["n_frames"] == 26
    with pytest.raises(SystemExit):
        main(["bench", "closedloop", "--worlds", "0", "--out", str(out)])
