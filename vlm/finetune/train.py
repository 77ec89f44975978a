"""The (Q)LoRA training loop: one stage at a time, resumable after a kill.

A plain torch loop over :mod:`accelerate` (device placement, DDP, mixed precision)
rather than ``transformers.Trainer``: every optimiser step is a pure function of the
step number (which samples, which dropout seed), so a checkpoint only needs the
adapter, optimiser and scheduler state, and a resumed run reproduces the uninterrupted
one. Under ``accelerate launch`` each process takes its slice of every micro-batch
group; only the main process writes files.

Layout of a stage folder (``<output_dir>/<stage name>/``)::

    checkpoints/step-000050/    adapter_model.safetensors, optimizer.pt, scheduler.pt,
                                trainer_state.json   (written to a temp folder, renamed)
    checkpoints/latest          name of the newest complete checkpoint (a plain
                                ``step-NNNNNN`` folder name, checked before use)
    adapter/                    the final LoRA adapter (peft format)
    merged/                     optional merged full model (merge_adapter: true)
    loss_curve.csv, loss_curve.png, dataset_stats.json, done.json
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scenes.errors import BackendError, ConfigError, DataFormatError, MissingFileError
from scenes.io import atomic_write_text, read_json, stable_hash, write_json
from vlm.finetune.dataset import ChatSample, collate, dataset_stats, encode_sample
from vlm.finetune.recipe import FinetuneConfig, StageConfig, grad_accum_steps, world_size

LOSS_COLUMNS = ("step", "epoch", "loss", "lr", "answer_tokens", "grad_norm")


@dataclass(frozen=True)
class StagePlan:
    """How a stage's samples map onto optimiser steps.

    Attributes:
        n_samples: samples in the stage.
        micro_batch: samples per micro-batch summed over all processes.
        micro_per_epoch: micro-batches per epoch (the last one wraps around).
        accum: micro-batches per optimiser step.
        steps_per_epoch: optimiser steps per epoch (the last may use fewer micro-batches).
        total_steps: optimiser steps of the stage.
    """

    n_samples: int
    micro_batch: int
    micro_per_epoch: int
    accum: int
    steps_per_epoch: int
    total_steps: int

    def step_indices(self, step: int, seed: int, rank: int, per_device: int) -> list[list[int]]:
        """Sample indices of each micro-batch this process runs at optimiser ``step`` (0-based).

        Epoch ``e`` visits the samples in ``default_rng([seed, e]).permutation``; micro-batch
        ``j`` of the epoch holds positions ``j*B .. j*B+B-1`` (wrapping), of which process
        ``rank`` takes ``rank*per_device ..`` (B = micro_batch).
        """
        epoch, group = divmod(step, self.steps_per_epoch)
        order = np.random.default_rng([seed, epoch]).permutation(self.n_samples)
        first = group * self.accum
        last = min(first + self.accum, self.micro_per_epoch)
        out = []
        for j in range(first, last):
            pos = [(j * self.micro_batch + rank * per_device + k) % self.n_samples
                   for k in range(per_device)]
            out.append([int(order[p]) for p in pos])
        return out


def plan_stage(n_samples: int, cfg: FinetuneConfig, stage: StageConfig,
               n_devices: int | None = None) -> StagePlan:
    """Steps of a stage from its sample count, batch settings, epochs and ``max_steps``."""
    if n_samples < 1:
        raise ConfigError(f"stage {stage.name!r} has no training samples.",
                          key=f"stages.{stage.name}.train_flights",
                          fix="check that its flights have PathGuides in the train split")
    devices = world_size() if n_devices is None else n_devices
    accum = grad_accum_steps(cfg, devices)
    micro = cfg.optim.per_device_batch_size * devices
    micro_per_epoch = math.ceil(n_samples / micro)
    steps_per_epoch = math.ceil(micro_per_epoch / accum)
    total = max(1, math.ceil(stage.epochs * steps_per_epoch))
    if stage.max_steps is not None:
        total = min(total, stage.max_steps)
    return StagePlan(n_samples, micro, micro_per_epoch, accum, steps_per_epoch, total)


@dataclass(frozen=True)
class StageResult:
    """What a finished stage left on disk."""

    name: str
    label: str
    stage_dir: Path
    adapter_dir: Path
    merged_dir: Path | None
    n_samples: int
    total_steps: int
    first_loss: float
    final_loss: float
    resumed_from_step: int
    loss_csv: Path
    loss_png: Path | None
    key: str


# ---------------------------------------------------------------- model


def torch_dtype(precision: str) -> Any:
    import torch

    return {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}[precision]


def lora_target(cfg: FinetuneConfig) -> str | list[str]:
    """peft ``target_modules``: a regex keeping LoRA off the vision tower when ``language_only``."""
    names = list(cfg.lora.target_modules)
    if not cfg.lora.language_only:
        return names
    alt = "|".join(sorted(set(names)))
    return rf"^(?!.*\bvisual\b)(?:.*\.)?(?:{alt})$"


def load_base_model(model_id: str, cfg: FinetuneConfig, device: str, *, quantize: bool | None = None
                    ) -> Any:
    """``Qwen2_5_VLForConditionalGeneration`` in the recipe's precision (4-bit NF4 when asked)."""
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    quant = cfg.quant.load_in_4bit if quantize is None else quantize
    kwargs: dict[str, Any] = {"dtype": torch_dtype(cfg.precision)}
    if quant:
        if device != "cuda":
            raise ConfigError("4-bit quantisation needs a CUDA device.", key="quant.load_in_4bit")
        from transformers import BitsAndBytesConfig

        kwargs["quantization_config"] = BitsAndBytesConfig(
            load_in_4bit=True, bnb_4bit_quant_type=cfg.quant.quant_type,
            bnb_4bit_use_double_quant=cfg.quant.double_quant,
            bnb_4bit_compute_dtype=getattr(torch, cfg.quant.compute_dtype))
        kwargs["device_map"] = {"": int(os.environ.get("LOCAL_RANK", "0"))}
    try:
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_id, **kwargs)
    except OSError as err:
        raise BackendError(f"cannot load model {model_id!r}: {err}") from None
    return model


def attach_lora(model: Any, cfg: FinetuneConfig, init_adapter: Path | None, device: str) -> Any:
    """Wrap ``model`` with a trainable LoRA: a fresh one, or ``init_adapter`` continued."""
    from peft import LoraConfig, PeftModel, get_peft_model, prepare_model_for_kbit_training

    if cfg.quant.load_in_4bit:
        model = prepare_model_for_kbit_training(
            model, use_gradient_checkpointing=cfg.gradient_checkpointing,
            gradient_checkpointing_kwargs={"use_reentrant": False})
    elif cfg.gradient_checkpointing:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        model.enable_input_require_grads()
    model.config.use_cache = False
    if init_adapter is not None:
        return PeftModel.from_pretrained(model, str(init_adapter), is_trainable=True)
    lcfg = LoraConfig(r=cfg.lora.r, lora_alpha=cfg.lora.alpha, lora_dropout=cfg.lora.dropout,
                      target_modules=lora_target(cfg), bias=cfg.lora.bias, task_type="CAUSAL_LM")
    return get_peft_model(model, lcfg)


def make_optimizer(params: Sequence[Any], cfg: FinetuneConfig, lr: float) -> Any:
    import torch

    if cfg.optim.optimizer == "paged_adamw_8bit":
        try:
            import bitsandbytes as bnb
        except ImportError:
            raise ConfigError("optimizer 'paged_adamw_8bit' needs bitsandbytes.", key="optim.optimizer",
                              fix="pip install bitsandbytes (CUDA), or use adamw_torch") from None
        return bnb.optim.PagedAdamW8bit(params, lr=lr, betas=cfg.optim.adam_betas,
                                        weight_decay=cfg.optim.weight_decay)
    return torch.optim.AdamW(params, lr=lr, betas=cfg.optim.adam_betas,
                             weight_decay=cfg.optim.weight_decay)


def make_scheduler(optimizer: Any, cfg: FinetuneConfig, total_steps: int) -> Any:
    from transformers import (
        get_constant_schedule_with_warmup,
        get_cosine_schedule_with_warmup,
        get_linear_schedule_with_warmup,
    )

    warmup = int(round(cfg.optim.warmup_ratio * total_steps))
    if cfg.optim.scheduler == "cosine":
        return get_cosine_schedule_with_warmup(optimizer, warmup, total_steps)
    if cfg.optim.scheduler == "linear":
        return get_linear_schedule_with_warmup(optimizer, warmup, total_steps)
    return get_constant_schedule_with_warmup(optimizer, warmup)


# ---------------------------------------------------------------- checkpoints


def _trainable_state(model: Any) -> dict[str, Any]:
    from peft.utils import get_peft_model_state_dict

    # The frozen base embeddings / lm_head are never trained here, so never saved.
    state = get_peft_model_state_dict(model, save_embedding_layers=False)
    return {k: v.detach().contiguous().cpu() for k, v in state.items()}


def save_checkpoint(ckpt_root: Path, step: int, model: Any, optimizer: Any, scheduler: Any,
                    state: dict[str, Any], keep: int) -> Path:
    """Write ``step-XXXXXX/`` into a temporary folder, rename it, then point ``latest`` at it."""
    import torch
    from safetensors.torch import save_file

    ckpt_root.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:06d}"
    final = ckpt_root / name
    tmp = ckpt_root / f".{name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    save_file(_trainable_state(model), str(tmp / "adapter_model.safetensors"))
    # Plain tensors, numbers and containers only: resume loads them with weights_only=True.
    torch.save(plain_state(optimizer.state_dict(), "optimizer"), tmp / "optimizer.pt")
    torch.save(plain_state(scheduler.state_dict(), "scheduler"), tmp / "scheduler.pt")
    write_json(tmp / "trainer_state.json", state)
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    atomic_write_text(ckpt_root / "latest", name + "\n")
    done = sorted(p for p in ckpt_root.glob("step-*") if p.is_dir())
    for old in done[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


#: What ``checkpoints/latest`` may hold: the plain name of a folder :func:`save_checkpoint` writes.
_CHECKPOINT_NAME = re.compile(r"step-[0-9]{6,}")


def plain_state(obj: Any, where: str) -> Any:
    """``obj`` (a state dict) with only what ``torch.load(weights_only=True)`` reads back:
    tensors, numbers, strings, None and dict/list/tuple of them (numpy scalars and arrays
    converted). Anything else is refused here, at save time, rather than at resume."""
    import torch

    if obj is None or isinstance(obj, (bool, int, float, str, torch.Tensor)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.copy())
    if isinstance(obj, dict):
        return {k: plain_state(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        items = [plain_state(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if isinstance(obj, list) else tuple(items)
    raise BackendError(f"cannot checkpoint {where}: a {type(obj).__name__} is not plain data "
                       "(tensors, numbers, strings, lists, dicts), so resume could not load it "
                       "safely.")


def latest_checkpoint(ckpt_root: Path) -> Path | None:
    """The newest complete checkpoint (``latest`` pointer; partial temp folders ignored).

    None when there is no pointer (a fresh stage). The pointer must name a complete
    ``step-NNNNNN`` folder directly inside ``ckpt_root`` -- no separators, ``..`` or absolute
    paths, no link out of the folder; anything else is refused (DataFormatError, one line)
    rather than followed: resume loads files from where it points.
    """
    pointer = ckpt_root / "latest"
    if not pointer.is_file():
        return None
    text = pointer.read_text(encoding="utf-8", errors="replace").strip()
    fix = f"delete {pointer} (and any folder it should not point at) to start this stage afresh"
    if not _CHECKPOINT_NAME.fullmatch(text):
        raise DataFormatError(f"holds {text[:80]!r}, not the name of a checkpoint folder "
                              "(step-NNNNNN, inside checkpoints/); refusing to follow it.",
                              path=pointer, fix=fix)
    path = ckpt_root / text
    if (not (path / "trainer_state.json").is_file()
            or path.resolve().parent != ckpt_root.resolve()):
        raise DataFormatError(f"points at {text}, which is missing, incomplete or outside "
                              f"{ckpt_root}.", path=pointer, fix=fix)
    return path


def _load_state(path: Path) -> Any:
    """A ``torch.save``d state dict, read with ``weights_only=True`` (tensors and plain data
    only: a planted pickle cannot run code); refused with one line otherwise."""
    import pickle

    import torch

    if not path.is_file():
        raise MissingFileError(path, "checkpoint state file",
                               f"delete {path.parent.parent / 'latest'} to start this stage afresh")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as err:
        first = next((ln.strip() for ln in str(err).splitlines() if ln.strip()), type(err).__name__)
        raise DataFormatError(f"refused to load: not a plain state dict of tensors and numbers "
                              f"(torch.load weights_only=True: {first[:200]}).", path=path,
                              fix=f"delete {path.parent} and the checkpoints/latest pointer, then "
                                  "rerun to start this stage afresh") from None


def load_checkpoint(path: Path, model: Any, optimizer: Any, scheduler: Any) -> dict[str, Any]:
    from peft.utils import set_peft_model_state_dict
    from safetensors.torch import load_file

    # Both state files are checked before anything is loaded into the model.
    opt_state = _load_state(path / "optimizer.pt")
    sched_state = _load_state(path / "scheduler.pt")
    set_peft_model_state_dict(model, load_file(str(path / "adapter_model.safetensors")))
    optimizer.load_state_dict(opt_state)
    scheduler.load_state_dict(sched_state)
    return read_json(path / "trainer_state.json", "trainer state")


def save_adapter(model: Any, out_dir: Path) -> Path:
    """``model.save_pretrained`` into a temporary folder, then rename onto ``out_dir``."""
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    model.save_pretrained(str(tmp), save_embedding_layers=False)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return out_dir


def merge_adapter(model_id: str, adapter_dir: Path, out_dir: Path, cfg: FinetuneConfig,
                  device: str) -> Path:
    """Merge a LoRA into an unquantised copy of the base model and save it with the processor."""
    from peft import PeftModel
    from transformers import AutoProcessor

    base = load_base_model(model_id, cfg, device, quantize=False)
    merged = PeftModel.from_pretrained(base, str(adapter_dir)).merge_and_unload()
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    merged.save_pretrained(str(tmp))
    AutoProcessor.from_pretrained(model_id).save_pretrained(str(tmp))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    del merged, base
    gc.collect()
    return out_dir


# ---------------------------------------------------------------- loss curve


def write_loss_curve(rows: Sequence[dict[str, Any]], csv_path: Path, png_path: Path | None,
                     title: str = "") -> Path | None:
    """Loss rows -> CSV (atomic) and, when matplotlib is present, a PNG."""
    lines = [",".join(LOSS_COLUMNS)]
    for r in rows:
        lines.append(",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c])
                              for c in LOSS_COLUMNS))
    atomic_write_text(csv_path, "\n".join(lines) + "\n")
    if png_path is None or not rows:
        return None
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scenes.io import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], lw=1.5)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("answer-token cross-entropy")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(png_path, buf.getvalue())
    return png_path


# ---------------------------------------------------------------- stage


def _accumulate(model: Any, batches: Sequence[dict[str, Any]], accelerator: Any) -> tuple[float, int]:
    """Forward/backward every micro-batch of one optimiser step; returns (loss, answer tokens).

    Each micro-batch's mean token loss is weighted by its share of the step's answer
    tokens, so the gradient is that of the mean over all answer tokens of the step
    (micro-batches of different lengths count per token, not per batch). DDP gradient
    synchronisation happens on the last micro-batch only. Kept in its own function so
    the activations and logits die with its frame before the next step.
    """
    n_tokens = sum(int((b["labels"][:, 1:] != -100).sum()) for b in batches)
    total = 0.0
    for j, cpu_batch in enumerate(batches):
        batch = {k: v.to(accelerator.device) for k, v in cpu_batch.items()}
        sync = j == len(batches) - 1
        ctx = contextlib.nullcontext() if sync else accelerator.no_sync(model)
        with ctx:
            out = model(**batch)
            w = int((batch["labels"][:, 1:] != -100).sum()) / max(n_tokens, 1)
            loss = out.loss * w
            accelerator.backward(loss)
        total += float(loss.detach())
        del out, loss, batch
    return total, n_tokens


def stage_key(cfg: FinetuneConfig, stage: StageConfig, samples: Sequence[ChatSample],
              init_key: str | None) -> str:
    """Hash of everything that determines a stage's result (config, samples, its start)."""
    return stable_hash(cfg.model, asdict(cfg.lora), asdict(cfg.quant), asdict(cfg.optim),
                       asdict(stage), cfg.precision, cfg.seed,
                       [(s.query.query_id, s.answer_text, s.prompt_text) for s in samples], init_key)


def train_stage(cfg: FinetuneConfig, stage: StageConfig, samples: Sequence[ChatSample], *,
                processor: Any, init_adapter: Path | None = None, init_key: str | None = None,
                device: str = "cpu", on_step: Callable[[int, float], None] | None = None,
                progress: bool = True) -> StageResult:
    """Train one stage (or return its finished result), resuming from its latest checkpoint.

    ``on_step(step, loss)`` is called after each optimiser step (1-based), e.g. for
    logging; an exception it raises stops training like a kill would.
    """
    import torch
    from accelerate import Accelerator
    from tqdm.auto import tqdm

    stage_dir = cfg.output_dir / stage.name
    key = stage_key(cfg, stage, samples, init_key)
    done_path = stage_dir / "done.json"
    if done_path.is_file():
        done = read_json(done_path, "stage result")
        if done.get("key") == key:
            return _result_from_json(done)
    plan = plan_stage(len(samples), cfg, stage)
    mixed = {"bf16": "bf16", "fp16": "fp16", "fp32": "no"}[cfg.precision]
    accelerator = Accelerator(mixed_precision=mixed if device == "cuda" else "no", cpu=device == "cpu")
    main = accelerator.is_main_process
    if main:
        stage_dir.mkdir(parents=True, exist_ok=True)
        write_json(stage_dir / "dataset_stats.json", asdict(dataset_stats(samples, processor)))
    base = load_base_model(cfg.model, cfg, device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)  # LoRA A matrices are drawn from the global generator
        model = attach_lora(base, cfg, init_adapter, device)
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise BackendError("the LoRA adapter has no trainable parameters; check lora.target_modules.")
    optimizer = make_optimizer(params, cfg, stage.learning_rate)
    scheduler = make_scheduler(optimizer, cfg, plan.total_steps)
    model, optimizer = accelerator.prepare(model, optimizer)
    ckpt_root = stage_dir / "checkpoints"
    start, rows = 0, []
    ckpt = latest_checkpoint(ckpt_root)
    if ckpt is not None:
        state = load_checkpoint(ckpt, accelerator.unwrap_model(model), optimizer, scheduler)
        if state.get("key") != key:
            raise ConfigError(f"checkpoint {ckpt} was made by a different configuration or data.",
                              key=f"stages.{stage.name}",
                              fix=f"delete {ckpt_root} to start this stage afresh, or use another output_dir")
        start, rows = int(state["step"]), list(state["rows"])
    resumed_from = start
    pad_id = processor.tokenizer.pad_token_id
    model.train()
    bar = tqdm(total=plan.total_steps, initial=start, desc=f"finetune {stage.name}",
               disable=not (progress and main))
    for step in range(start, plan.total_steps):
        torch.manual_seed(cfg.seed * 1_000_003 + step)  # dropout draws: a function of the step
        groups = plan.step_indices(step, cfg.seed, accelerator.process_index,
                                   cfg.optim.per_device_batch_size)
        batches = [collate([encode_sample(processor, samples[i]) for i in g], pad_id) for g in groups]
        total_loss, n_tokens = _accumulate(model, batches, accelerator)
        grad_norm = accelerator.clip_grad_norm_(params, cfg.optim.max_grad_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        del batches
        loss_t = torch.tensor(total_loss, device=accelerator.device)
        mean_loss = float(accelerator.reduce(loss_t, reduction="mean"))
        n_tokens = int(accelerator.reduce(torch.tensor(n_tokens, device=accelerator.device),
                                          reduction="sum"))
        if not math.isfinite(mean_loss):
            raise BackendError(f"stage {stage.name}: loss became {mean_loss} at step {step + 1}; "
                               "lower the learning rate or check the data.")
        rows.append({"step": step + 1, "epoch": round((step + 1) / plan.steps_per_epoch, 4),
                     "loss": mean_loss, "lr": float(scheduler.get_last_lr()[0]),
                     "answer_tokens": n_tokens, "grad_norm": float(grad_norm)})
        bar.update(1)
        bar.set_postfix(loss=f"{mean_loss:.4f}")
        last = step + 1 == plan.total_steps
        if main and ((step + 1) % cfg.save_every_steps == 0 or last):
            state = {"key": key, "step": step + 1, "total_steps": plan.total_steps, "rows": rows,
                     "plan": asdict(plan)}
            save_checkpoint(ckpt_root, step + 1, accelerator.unwrap_model(model), optimizer,
                            scheduler, state, cfg.keep_checkpoints)
            write_loss_curve(rows, stage_dir / "loss_curve.csv", None)
        accelerator.wait_for_everyone()
        if on_step is not None:
            on_step(step + 1, mean_loss)
    bar.close()
    del params
    adapter_dir = stage_dir / "adapter"
    merged_dir = None
    png = None
    if main:
        save_adapter(accelerator.unwrap_model(model), adapter_dir)
        png = write_loss_curve(rows, stage_dir / "loss_curve.csv", stage_dir / "loss_curve.png",
                               title=f"{stage.row_label}: {len(samples)} samples, lr {stage.learning_rate:g}")
    accelerator.wait_for_everyone()
    del model, optimizer, scheduler
    accelerator.free_memory()
    gc.collect()
    if device == "cuda":
        torch.cuda.empty_cache()
    if main and cfg.merge_adapter:
        merged_dir = merge_adapter(cfg.model, adapter_dir, stage_dir / "merged", cfg, device)
    result = StageResult(stage.name, stage.row_label, stage_dir, adapter_dir, merged_dir, len(samples),
                         plan.total_steps, float(rows[0]["loss"]) if rows else math.nan,
                         float(rows[-1]["loss"]) if rows else math.nan, resumed_from,
                         stage_dir / "loss_curve.csv", png, key)
    if main:
        write_json(done_path, {**asdict(result), "rows": rows})
    return result


def _result_from_json(d: dict[str, Any]) -> StageResult:
    def p(v: Any) -> Path | None:
        return None if v is None else Path(v)

    return StageResult(d["name"], d["label"], Path(d["stage_dir"]), Path(d["adapter_dir"]),
                       p(d.get("merged_dir")), int(d["n_samples"]), int(d["total_steps"]),
                       float(d["first_loss"]), float(d["final_loss"]), int(d["resumed_from_step"]),
                       Path(d["loss_csv"]), p(d.get("loss_png")), d["key"])


def finished_stage(stage_dir: Path) -> StageResult | None:
    """The result of a finished stage folder (its ``done.json``), or None."""
    path = stage_dir / "done.json"
    if not path.is_file():
        return None
    return _result_from_json(read_json(path, "stage result"))
