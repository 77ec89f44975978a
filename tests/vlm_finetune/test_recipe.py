"""The recipe: shipped defaults are the paper's, the config check rejects what cannot work."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scenes.errors import ConfigError
from vlm.finetune.recipe import (
    FlightSource,
    OptimConfig,
    QuantConfig,
    StageConfig,
    check_config,
    finetune_config_from_mapping,
    grad_accum_steps,
    load_finetune_config,
    with_overrides,
)
from vlm.finetune.train import lora_target, plan_stage

SHIPPED = Path(__file__).resolve().parents[2] / "vlm" / "finetune" / "configs" / "qwen2.5-vl-7b-qlora.yaml"


def test_shipped_config_has_the_papers_defaults() -> None:
    cfg = load_finetune_config(SHIPPED)
    assert cfg.quant.load_in_4bit and cfg.quant.quant_type == "nf4" and cfg.quant.double_quant
    assert cfg.optim.optimizer == "paged_adamw_8bit" and cfg.optim.scheduler == "cosine"
    assert cfg.optim.effective_batch_size == 8 and cfg.precision == "bf16"
    assert cfg.data.max_pixels == 768 * 28 * 28 and cfg.data.n_waypoints == 16
    d1, d2 = cfg.stages
    assert (d1.epochs, d1.learning_rate, d1.init, d1.train_flights) == (3, 2e-4, "fresh", ("D1",))
    assert (d2.epochs, d2.learning_rate, d2.init, d2.train_flights) == (1, 5e-5, "previous", ("D2",))
    assert d2.row_label == "D1 -> D2"
    # Flight folders resolve against the YAML's folder.
    assert cfg.data.flights[0].path == SHIPPED.parent / "data" / "D1"
    # Per-device batch 1 on one GPU: 8 micro-batches per optimiser step.
    assert grad_accum_steps(cfg, 1) == 8


def _ok_config(tmp_path: Path, **kw: object):  # type: ignore[no-untyped-def]
    for name in ("D1", "D2"):
        (tmp_path / name).mkdir(exist_ok=True)
    cfg = load_finetune_config(SHIPPED)
    cfg = with_overrides(cfg, flights=[f"D1={tmp_path / 'D1'}", f"D2={tmp_path / 'D2'}"])
    return replace(cfg, **kw)  # type: ignore[arg-type]


def test_paper_recipe_passes_the_check_on_a_cuda_machine(tmp_path: Path) -> None:
    check_config(_ok_config(tmp_path), n_devices=1, cuda_available=True)


def test_four_bit_without_cuda_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"quant\.load_in_4bit.*needs a CUDA device"):
        check_config(_ok_config(tmp_path), n_devices=1, cuda_available=False)


def test_paged_optimizer_without_cuda_is_rejected(tmp_path: Path) -> None:
    cfg = _ok_config(tmp_path, quant=QuantConfig(load_in_4bit=False))
    with pytest.raises(ConfigError, match=r"optim\.optimizer.*paged_adamw_8bit"):
        check_config(cfg, n_devices=1, cuda_available=False)


@pytest.mark.parametrize(("per_device", "devices"), [(3, 1), (1, 3), (2, 3)])
def test_effective_batch_not_divisible_is_rejected(tmp_path: Path, per_device: int, devices: int) -> None:
    cfg = _ok_config(tmp_path, optim=OptimConfig(per_device_batch_size=per_device))
    with pytest.raises(ConfigError, match=r"effective batch 8 is not divisible by per-device batch "
                       rf"{per_device} x {devices} device"):
        check_config(cfg, n_devices=devices, cuda_available=True)


def test_missing_flight_folder_and_unknown_stage_flight(tmp_path: Path) -> None:
    cfg = _ok_config(tmp_path)
    gone = replace(cfg, data=replace(cfg.data, flights=(FlightSource(path=tmp_path / "nope", name="D1"),
                                                        cfg.data.flights[1])))
    with pytest.raises(ConfigError, match=r"flight folder .*nope does not exist"):
        check_config(gone, n_devices=1, cuda_available=True)
    bad = replace(cfg, stages=(StageConfig("d1", ("D3",)),))
    with pytest.raises(ConfigError, match=r"trains on flight 'D3'"):
        check_config(bad, n_devices=1, cuda_available=True)


def test_config_errors_on_load() -> None:
    base = {"model": "m", "output_dir": "o", "data": {}, "stages": [{"name": "a", "train_flights": ["D1"]}]}
    with pytest.raises(ConfigError, match=r"did you mean 'optim.effective_batch_size'"):
        finetune_config_from_mapping({**base, "optim": {"effective_batch": 8}})
    with pytest.raises(ConfigError, match=r"no previous adapter"):
        finetune_config_from_mapping({**base, "stages": [{"name": "a", "train_flights": ["D1"],
                                                          "init": "previous"}]})
    with pytest.raises(ConfigError, match=r"plain folder name"):
        finetune_config_from_mapping({**base, "stages": [{"name": "D1 -> D2", "train_flights": ["D1"]}]})
    with pytest.raises(ConfigError, match=r"not NAME=DIR"):
        with_overrides(finetune_config_from_mapping(base), flights=["D1"])


def test_plan_stage_known_answer() -> None:
    # Paper D1: 69 train frames x 5 PathGuides = 345 samples, batch 1 x accumulation 8.
    cfg = finetune_config_from_mapping({"model": "m", "output_dir": "o", "data": {},
                                        "stages": [{"name": "d1", "train_flights": ["D1"]}]})
    plan = plan_stage(345, cfg, cfg.stages[0], n_devices=1)
    assert (plan.accum, plan.micro_per_epoch, plan.steps_per_epoch, plan.total_steps) == (8, 345, 44, 132)
    plan2 = plan_stage(345, cfg, cfg.stages[0], n_devices=2)
    assert (plan2.accum, plan2.micro_per_epoch, plan2.steps_per_epoch) == (4, 173, 44)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 40), per_device=st.sampled_from([1, 2]), devices=st.sampled_from([1, 2]),
       eff_mult=st.integers(1, 3), seed=st.integers(0, 5))
def test_every_sample_is_seen_once_per_epoch(n: int, per_device: int, devices: int, eff_mult: int,
                                             seed: int) -> None:
    cfg = finetune_config_from_mapping({
        "model": "m", "output_dir": "o", "data": {}, "seed": seed,
        "optim": {"per_device_batch_size": per_device, "effective_batch_size": per_device * devices * eff_mult},
        "stages": [{"name": "a", "train_flights": ["D1"], "epochs": 2}]})
    plan = plan_stage(n, cfg, cfg.stages[0], n_devices=devices)
    for epoch in range(2):
        seen: list[int] = []
        for step in range(epoch * plan.steps_per_epoch, (epoch + 1) * plan.steps_per_epoch):
            for rank in range(devices):
                for group in plan.step_indices(step, seed, rank, per_device):
                    seen.extend(group)
        # Every sample at least once; only the wrap-around of the last micro-batch repeats.
        assert set(seen) == set(range(n))
        assert len(seen) == plan.micro_per_epoch * plan.micro_batch


def test_lora_target_keeps_the_vision_tower_out() -> None:
    import re

    cfg = finetune_config_from_mapping({"model": "m", "output_dir": "o", "data": {},
                                        "stages": [{"name": "a", "train_flights": ["D1"]}]})
    pattern = lora_target(cfg)
    assert isinstance(pattern, str)
    assert re.fullmatch(pattern, "model.language_model.layers.0.self_attn.q_proj")
    assert re.fullmatch(pattern, "model.language_model.layers.1.mlp.down_proj")
    assert not re.fullmatch(pattern, "model.visual.blocks.0.mlp.down_proj")
    assert not re.fullmatch(pattern, "model.visual.merger.mlp.0")
