"""The QLoRA fine-tuning recipe as a typed config (paper Sec. "Fine-Tuning Setup").

Defaults are the paper's: 4-bit NF4 with double quantisation, paged 8-bit AdamW, a
cosine schedule, lr 2e-4, effective batch 8 through gradient accumulation, 3 epochs,
BF16, at most 768 visual tokens per image; then a second stage that continues from the
first stage's adapter on the second flight for 1 epoch at 5e-5 (D1 -> D2).

The paper does not state the LoRA rank, alpha, dropout or target modules, the warm-up
or the weight decay; the defaults here (r 16, alpha 32, dropout 0.05, every attention
and MLP projection of the language model, no warm-up, no weight decay) are common
QLoRA choices and are marked as ours in the shipped YAML.

:func:`load_finetune_config` reads the YAML, resolves relative paths against the
file's folder, and :func:`check_config` rejects settings that cannot work on this
machine (one :class:`~scenes.errors.ConfigError` each).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from scenes.config import from_dict, load_mapping
from scenes.errors import ConfigError

LORA_TARGETS_DEFAULT: tuple[str, ...] = (
    "q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj",
)


@dataclass(frozen=True)
class QuantConfig:
    """bitsandbytes quantisation of the frozen base model (QLoRA). CUDA only."""

    load_in_4bit: bool = True
    quant_type: Literal["nf4", "fp4"] = "nf4"
    double_quant: bool = True
    compute_dtype: Literal["bfloat16", "float16", "float32"] = "bfloat16"


@dataclass(frozen=True)
class LoraSettings:
    """LoRA adapter shape (peft). ``language_only`` keeps the vision tower frozen and unadapted."""

    r: int = 16
    alpha: int = 32
    dropout: float = 0.05
    target_modules: tuple[str, ...] = LORA_TARGETS_DEFAULT
    language_only: bool = True
    bias: Literal["none", "all", "lora_only"] = "none"

    def __post_init__(self) -> None:
        if self.r < 1:
            raise ConfigError(f"LoRA rank must be >= 1, got {self.r}.", key="lora.r")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"LoRA dropout must be in [0, 1), got {self.dropout}.", key="lora.dropout")
        if not self.target_modules:
            raise ConfigError("no LoRA target modules.", key="lora.target_modules",
                              fix=f"e.g. {list(LORA_TARGETS_DEFAULT)}")


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule. ``effective_batch_size`` = per-device batch x devices x accumulation."""

    optimizer: Literal["paged_adamw_8bit", "adamw_torch"] = "paged_adamw_8bit"
    scheduler: Literal["cosine", "linear", "constant"] = "cosine"
    warmup_ratio: float = 0.0
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    per_device_batch_size: int = 1
    effective_batch_size: int = 8
    adam_betas: tuple[float, float] = (0.9, 0.999)

    def __post_init__(self) -> None:
        if self.per_device_batch_size < 1:
            raise ConfigError(f"must be >= 1, got {self.per_device_batch_size}.",
                              key="optim.per_device_batch_size")
        if self.effective_batch_size < 1:
            raise ConfigError(f"must be >= 1, got {self.effective_batch_size}.",
                              key="optim.effective_batch_size")
        if not 0.0 <= self.warmup_ratio < 1.0:
            raise ConfigError(f"must be in [0, 1), got {self.warmup_ratio}.", key="optim.warmup_ratio")


@dataclass(frozen=True)
class FlightSource:
    """One flight folder and how its annotated frames split into train / test.

    The split is the toolkit's spatially separated block split
    (``scenes.split.block_split``): blocks of ``block_size`` consecutive frames go
    wholly to one side, ``test_fraction`` (or ``n_test_frames``) of them to test.
    ``name`` is the label this config uses for the flight (stages, evaluation rows;
    default: the folder name); query ids keep the name in ``flight.json``.
    """

    path: Path
    name: str | None = None
    test_fraction: float | None = 0.3
    n_test_frames: int | None = None
    block_size: int = 10
    split_seed: int = 0
    adapter: str | None = None


@dataclass(frozen=True)
class DataConfig:
    """How PathGuide queries become chat samples (the same views the planner sends)."""

    flights: tuple[FlightSource, ...] = ()
    max_pixels: int = 768 * 28 * 28
    min_pixels: int = 56 * 56
    corridor_margin_frac: float = 0.25
    corridor_min_side_px: int = 112
    convention: Literal["input_px", "image1_px", "norm1000"] = "input_px"
    n_waypoints: int = 16
    prompt_version: str = "v1"
    system_prompt: str | None = None
    pathguide_indices: tuple[int, ...] | None = None
    max_samples_per_stage: int | None = None

    def __post_init__(self) -> None:
        if self.max_pixels < 4 * 28 * 28:
            raise ConfigError(f"max_pixels {self.max_pixels} is below 4 visual tokens (3136).",
                              key="data.max_pixels", fix="the paper uses 768*28*28 = 602112")
        if self.n_waypoints < 2:
            raise ConfigError(f"n_waypoints must be >= 2, got {self.n_waypoints}.", key="data.n_waypoints")


@dataclass(frozen=True)
class StageConfig:
    """One training stage.

    Attributes:
        name: output sub-folder and table row label (``D1``, ``D1->D2`` ...).
        train_flights: names of the flights whose train-split PathGuides are used.
        epochs: passes over this stage's samples.
        learning_rate: peak learning rate of the schedule.
        init: ``"fresh"`` (new LoRA) or ``"previous"`` (continue from the previous
            stage's final adapter).
        max_steps: cap on optimiser steps (None: from epochs).
        label: row label in the comparison table (default: the name).
    """

    name: str
    train_flights: tuple[str, ...]
    epochs: float = 3.0
    learning_rate: float = 2e-4
    init: Literal["fresh", "previous"] = "fresh"
    max_steps: int | None = None
    label: str | None = None

    @property
    def row_label(self) -> str:
        return self.label or self.name

    def __post_init__(self) -> None:
        if not self.name or not all(c.isalnum() or c in "-_." for c in self.name) \
                or self.name.startswith("."):
            raise ConfigError(f"stage name {self.name!r} must be a plain folder name (letters, digits, "
                              "'-', '_', '.').", key="stages.name", fix="put 'D1 -> D2' in 'label'")
        if self.epochs <= 0:
            raise ConfigError(f"epochs must be > 0, got {self.epochs}.", key=f"stages.{self.name}.epochs")
        if self.learning_rate <= 0:
            raise ConfigError(f"learning_rate must be > 0, got {self.learning_rate}.",
                              key=f"stages.{self.name}.learning_rate")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation hook after each stage (and zero-shot before the first)."""

    enabled: bool = True
    zero_shot: bool = True
    eval_flights: tuple[str, ...] | None = None
    split: Literal["test", "val", "train"] = "test"
    max_queries_per_flight: int | None = None
    max_new_tokens: int = 512
    seed: int = 0


@dataclass(frozen=True)
class FinetuneConfig:
    """Everything ``udav finetune`` needs.

    Relative flight and model paths resolve against the YAML's folder, ``output_dir``
    against the working directory.
    """

    model: str
    output_dir: Path
    data: DataConfig
    stages: tuple[StageConfig, ...]
    quant: QuantConfig = field(default_factory=QuantConfig)
    lora: LoraSettings = field(default_factory=LoraSettings)
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    precision: Literal["bf16", "fp16", "fp32"] = "bf16"
    gradient_checkpointing: bool = True
    seed: int = 0
    save_every_steps: int = 50
    keep_checkpoints: int = 2
    log_every_steps: int = 1
    merge_adapter: bool = False
    device: Literal["auto", "cuda", "cpu"] = "auto"

    def __post_init__(self) -> None:
        if not self.stages:
            raise ConfigError("at least one stage is needed.", key="stages",
                              fix="e.g. stages: [{name: D1, train_flights: [D1]}]")
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ConfigError(f"stage names must be unique, got {names}.", key="stages")
        if self.stages[0].init == "previous":
            raise ConfigError(f"the first stage {self.stages[0].name!r} has no previous adapter.",
                              key=f"stages.{self.stages[0].name}.init", fix="use init: fresh")
        if self.save_every_steps < 1 or self.keep_checkpoints < 1 or self.log_every_steps < 1:
            raise ConfigError("save_every_steps, keep_checkpoints and log_every_steps must be >= 1.")


def _abs(base: Path, p: Path) -> Path:
    return p if p.is_absolute() else (base / p)


def resolve_paths(cfg: FinetuneConfig, base: Path) -> FinetuneConfig:
    """Flight folders and a local model path resolve against ``base`` (the YAML's folder);
    ``output_dir`` against the working directory (like ``udav run``'s ``out_dir``)."""
    flights = tuple(replace(f, path=_abs(base, f.path)) for f in cfg.data.flights)
    model = cfg.model
    if model.startswith((".", "/", "~")) or (base / model).is_dir():
        model = str(_abs(base, Path(model).expanduser()))
    return replace(cfg, model=model, output_dir=_abs(Path.cwd(), cfg.output_dir),
                   data=replace(cfg.data, flights=flights))


def finetune_config_from_mapping(data: dict[str, Any], *, base: Path | None = None,
                                 path: Path | None = None) -> FinetuneConfig:
    cfg = from_dict(FinetuneConfig, data, path=path)
    return resolve_paths(cfg, base or Path.cwd())


def load_finetune_config(path: str | Path, overrides: dict[str, Any] | None = None) -> FinetuneConfig:
    """Read a fine-tuning YAML/JSON (see ``vlm/finetune/configs/``), validated and resolved."""
    path = Path(path)
    data = load_mapping(path)
    if overrides:
        data.update(overrides)
    return finetune_config_from_mapping(data, base=path.resolve().parent, path=path)


def with_overrides(cfg: FinetuneConfig, *, flights: list[str] | tuple[str, ...] = (),
                   model: str | None = None) -> FinetuneConfig:
    """Command-line overrides: ``flights`` as ``NAME=DIR`` (absolute or relative to the cwd)."""
    srcs = list(cfg.data.flights)
    names = [flight_name(s) for s in srcs]
    for item in flights:
        name, sep, folder = item.partition("=")
        if not sep or not name or not folder:
            raise ConfigError(f"--flight {item!r} is not NAME=DIR.", key="data.flights")
        if name not in names:
            raise ConfigError(f"--flight {name!r}: the config has no flight of that name ({names}).",
                              key="data.flights")
        i = names.index(name)
        srcs[i] = replace(srcs[i], path=Path(folder).expanduser().resolve(), name=name)
    out = replace(cfg, data=replace(cfg.data, flights=tuple(srcs)))
    if model is not None:
        p = Path(model).expanduser()
        out = replace(out, model=str(p.resolve()) if p.is_dir() else model)
    return out


def flight_name(src: FlightSource) -> str:
    return src.name or src.path.name


def world_size() -> int:
    """Number of processes of this run (``accelerate launch`` / torchrun set WORLD_SIZE)."""
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        return 1


def is_main_process() -> bool:
    """Rank 0 of a distributed run (or the only process)."""
    try:
        return int(os.environ.get("RANK", "0")) == 0
    except ValueError:
        return True


def resolve_device(cfg: FinetuneConfig) -> str:
    import torch

    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return cfg.device


def grad_accum_steps(cfg: FinetuneConfig, n_devices: int | None = None) -> int:
    """Micro-batches per optimiser step: effective / (per-device x devices), exact."""
    n = world_size() if n_devices is None else n_devices
    per_step = cfg.optim.per_device_batch_size * n
    if cfg.optim.effective_batch_size % per_step:
        raise ConfigError(
            f"effective batch {cfg.optim.effective_batch_size} is not divisible by per-device batch "
            f"{cfg.optim.per_device_batch_size} x {n} device(s) = {per_step}.",
            key="optim.effective_batch_size",
            fix=f"use a multiple of {per_step} (e.g. {per_step * max(1, round(cfg.optim.effective_batch_size / per_step))}) "
            "or change per_device_batch_size / the number of processes")
    return cfg.optim.effective_batch_size // per_step


def check_config(cfg: FinetuneConfig, *, n_devices: int | None = None,
                 cuda_available: bool | None = None, path: str | Path | None = None) -> None:
    """Reject settings that cannot work here, one :class:`ConfigError` each.

    Checks: 4-bit quantisation or the paged 8-bit optimiser without a CUDA device
    (bitsandbytes kernels are CUDA only); bf16 on a GPU without bf16; effective batch
    not divisible by per-device batch x devices; a local model folder that does not
    exist; flights that do not exist or that stages / evaluation name but the data
    section lacks. Missing images are checked when the dataset is built
    (:func:`vlm.finetune.dataset.check_images`), since they need the flight read.
    """
    import torch

    cuda = torch.cuda.is_available() if cuda_available is None else cuda_available
    device = cfg.device if cfg.device != "auto" else ("cuda" if cuda else "cpu")
    if device == "cuda" and not cuda:
        raise ConfigError("device 'cuda' requested but no CUDA device is visible.", key="device",
                          path=path, fix="use device: auto or cpu")
    if cfg.quant.load_in_4bit and device != "cuda":
        raise ConfigError(
            "4-bit NF4 quantisation (QLoRA) needs a CUDA device (bitsandbytes), but this run is on "
            f"{device}.", key="quant.load_in_4bit", path=path,
            fix="set quant.load_in_4bit: false for plain LoRA, or run on a GPU")
    if cfg.optim.optimizer == "paged_adamw_8bit" and device != "cuda":
        raise ConfigError(
            f"optimizer 'paged_adamw_8bit' needs a CUDA device (bitsandbytes), but this run is on {device}.",
            key="optim.optimizer", path=path, fix="set optim.optimizer: adamw_torch, or run on a GPU")
    if (device == "cuda" and cfg.precision == "bf16" and torch.cuda.is_available()
            and not torch.cuda.is_bf16_supported()):
        raise ConfigError("precision bf16 requested but this GPU has no bf16 support.",
                          key="precision", path=path, fix="use precision: fp16 (or fp32)")
    if cfg.precision == "fp16" and device != "cuda":
        raise ConfigError("precision fp16 needs a CUDA device.", key="precision", path=path,
                          fix="use precision: fp32 or bf16 on CPU")
    grad_accum_steps(cfg, n_devices)
    looks_local = cfg.model.startswith(("/", ".", "~"))
    if looks_local and not Path(cfg.model).is_dir():
        raise ConfigError(f"model folder {cfg.model} does not exist.", key="model", path=path,
                          fix="point it at a folder holding config.json, or use a Hub id")
    if not cfg.data.flights:
        raise ConfigError("no flights given.", key="data.flights", path=path,
                          fix="add '- path: FLIGHT_DIR' entries")
    names: list[str] = []
    for i, src in enumerate(cfg.data.flights):
        if not src.path.is_dir():
            raise ConfigError(f"flight folder {src.path} does not exist.", key=f"data.flights[{i}].path",
                              path=path, fix="point it at a folder in the real-flight layout")
        names.append(flight_name(src))
    if len(set(names)) != len(names):
        raise ConfigError(f"flight names must be unique, got {names}.", key="data.flights", path=path,
                          fix="give each flight a distinct 'name'")
    for st in cfg.stages:
        for fl in st.train_flights:
            if fl not in names:
                raise ConfigError(f"stage {st.name!r} trains on flight {fl!r}, which is not in data.flights "
                                  f"({names}).", key=f"stages.{st.name}.train_flights", path=path)
    for fl in cfg.eval.eval_flights or ():
        if fl not in names:
            raise ConfigError(f"evaluation flight {fl!r} is not in data.flights ({names}).",
                              key="eval.eval_flights", path=path)
