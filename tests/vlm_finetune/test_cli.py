"""`udav finetune` through the real CLI entry point."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pipeline.cli import main
from tests.vlm_finetune.test_recipe import SHIPPED


def test_check_prints_the_dataset_statistics(tiny_qwen_dir: Path, sample_flight: Path, second_flight: Path,
                                             tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = yaml.safe_load(SHIPPED.read_text())
    cfg.update(model=str(tiny_qwen_dir), output_dir=str(tmp_path / "out"), precision="fp32", device="cpu")
    cfg["quant"]["load_in_4bit"] = False
    cfg["optim"]["optimizer"] = "adamw_torch"
    cfg["data"]["max_pixels"] = 16 * 28 * 28
    for fl in cfg["data"]["flights"]:
        fl.update(n_test_frames=1, block_size=1)
    path = tmp_path / "ft.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc = main(["finetune", "--config", str(path), "--flight", f"D1={sample_flight}",
               "--flight", f"D2={second_flight}", "--check"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "flight D1: 20 PathGuide queries train 15, val 0, test 5" in out
    assert "stage d1 (D1): 15 samples" in out and "stage d1_d2 (D1 -> D2): 15 samples" in out
    assert out.strip().endswith("config ok")
    assert not (tmp_path / "out").exists()  # a check trains nothing


def _has_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.skipif(_has_cuda(), reason="the 4-bit check only fires without a CUDA device")
def test_paper_recipe_on_cpu_is_one_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("D1", "D2"):
        (tmp_path / name).mkdir()
    rc = main(["finetune", "--config", str(SHIPPED), "--flight", f"D1={tmp_path / 'D1'}",
               "--flight", f"D2={tmp_path / 'D2'}", "--check"])
    err = capsys.readouterr().err
    assert rc == 1
    assert err.count("\n") == 1
    assert "quant.load_in_4bit" in err and "needs a CUDA device" in err and "Fix:" in err
