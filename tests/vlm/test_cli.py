"""`udav plan vlm` end to end: a flight folder and a queries JSONL, HTTP and tiny transformers."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from pipeline.cli import main
from scenes.records import read_predictions
from tests.tiny_qwen import tiny_qwen_dir  # noqa: F401  (session fixture)
from tests.vlm._server import ScriptedServer

PIX = 16 * 28 * 28


def _cfg(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "vlm.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_plan_vlm_on_the_sample_flight_over_http(sample_flight, tmp_path, capsys):
    out = tmp_path / "vlm.jsonl"
    with ScriptedServer() as srv:
        cfg = _cfg(tmp_path, {"backend": "openai",
                              "openai": {"model": "qwen-test", "base_urls": [srv.url], "backoff_s": 0.01},
                              "sampler": {"max_pixels": PIX}, "udav": {"k": 3, "k_ref": 3}})
        argv = ["plan", "vlm", "--config", str(cfg), "--queries", str(sample_flight), "--out", str(out),
                "--mode", "udav", "--taus", "0.0", "100", "--no-progress"]
        assert main(argv) == 0
        n_requests = len(srv.requests)
        assert srv.violations == []
        assert main(argv) == 0  # rerun: up to date, no requests
        assert len(srv.requests) == n_requests
    printed = capsys.readouterr().out
    assert "qwen_udav_tau0.00" in printed and "up to date" in printed
    recs = read_predictions(out)
    qids = {r.query_id for r in recs}
    assert {r.method for r in recs} == {"qwen_medoid_k3", "qwen_udav_tau0.00", "qwen_udav_tau100.00"}
    assert len(recs) == 3 * len(qids)
    # every query reconsidered at tau 0 (noisy answers), none at tau 100: one pass, n + n requests
    assert n_requests == 2 * len(qids)
    for r in recs:
        assert r.ok and r.waypoints.shape == (16, 2)
        if r.method == "qwen_udav_tau0.00":
            assert r.extra["stage"] == "reconsidered" and r.decision == "keep"
        if r.method == "qwen_udav_tau100.00":
            assert r.extra["stage"] == "initial"
    manifest = json.loads((tmp_path / "vlm.jsonl.manifest.json").read_text())
    assert manifest["mode"] == "udav" and manifest["model_ids"]["vlm"] == "openai:qwen-test"


def test_plan_vlm_deterministic_with_tiny_transformers_from_a_queries_file(tiny_qwen_dir, tmp_path):  # noqa: F811
    from scenes.images import write_rgb
    from tests.vlm.conftest import draw_frame

    write_rgb(tmp_path / "img" / "a.png", draw_frame())
    qfile = tmp_path / "queries.jsonl"
    qfile.write_text(json.dumps({"query_id": "X/a/1", "image": "img/a.png", "start": [40, 90],
                                 "target": [560, 250], "split": "test"}) + "\n")
    cfg = _cfg(tmp_path, {"backend": "transformers",
                          "transformers": {"model": str(tiny_qwen_dir), "device": "cpu",
                                           "min_pixels": 4 * 784, "max_pixels": PIX},
                          "sampler": {"max_pixels": PIX, "min_pixels": 4 * 784, "max_tokens": 12}})
    out = tmp_path / "det.jsonl"
    assert main(["plan", "vlm", "--config", str(cfg), "--queries", str(qfile), "--out", str(out),
                 "--mode", "deterministic", "--no-progress"]) == 0
    (rec,) = read_predictions(out)
    assert rec.method == "qwen_det" and rec.status == "invalid" and rec.reason  # random weights


def test_cli_errors_are_one_line(tmp_path, capsys):
    cfg = _cfg(tmp_path, {"backend": "openai", "sampler": {"convention": "pixels"}})
    assert main(["plan", "vlm", "--config", str(cfg), "--queries", str(tmp_path), "--out",
                 str(tmp_path / "o.jsonl")]) == 1
    err = capsys.readouterr().err
    assert "convention" in err and err.count("\n") == 1
    cfg = _cfg(tmp_path, {"backend": "openai", "sampler": {"convnetion": "input_px"}})
    assert main(["plan", "vlm", "--config", str(cfg), "--queries", str(tmp_path / "none"),
                 "--out", str(tmp_path / "o.jsonl")]) == 1
    assert "did you mean" in capsys.readouterr().err


def test_mismatched_pixel_budgets_are_refused_before_loading():
    import pytest

    from scenes.errors import ConfigError
    from vlm.backends.transformers_backend import TransformersConfig
    from vlm.plan import PlanVlmConfig, check_pixel_budgets
    from vlm.sampler import SamplerConfig

    bad = PlanVlmConfig(transformers=TransformersConfig(max_pixels=256 * 784),
                        sampler=SamplerConfig(max_pixels=768 * 784))
    with pytest.raises(ConfigError, match="pixel budget"):
        check_pixel_budgets(bad)
    check_pixel_budgets(PlanVlmConfig())


def test_shipped_example_configs_load():
    from importlib import resources

    from vlm.plan import check_pixel_budgets, load_plan_config

    for name in ("vllm.yaml", "transformers.yaml"):
        path = Path(str(resources.files("vlm.configs").joinpath(name)))
        cfg = load_plan_config(path)
        check_pixel_budgets(cfg)
        assert cfg.sampler.max_pixels == 768 * 28 * 28 and cfg.udav.k == 5
