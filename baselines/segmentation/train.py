"""The segmentation trainer: AdamW + warm-up/poly|cosine, class weights, accumulation, resume.

:class:`Trainer` fits any :class:`~baselines.segmentation.models.SegmentationModel` on
random augmented crops of labelled frames and, after every epoch, validates on full
frames (sliding window), appends the epoch's metrics to ``metrics.csv`` /
``metrics.json`` and writes a checkpoint atomically (see :mod:`.checkpoint`).

Reproducibility: every random draw is derived from ``train.seed`` and the epoch number
(model init: ``seed``; crop order: ``default_rng([seed, epoch, 1])``; augmentation of
crop ``i``: ``default_rng([seed, epoch, i])``; dropout / drop-path: torch's generator
re-seeded at each epoch start from ``SeedSequence([seed, epoch])``). A run killed after
epoch k and resumed from its checkpoint therefore repeats exactly what an uninterrupted
run does; RNG states are also stored in the checkpoint for inspection.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from baselines.segmentation.checkpoint import (
    last_checkpoint,
    mark_best,
    model_meta,
    restore_rng_states,
    rng_states,
    save_checkpoint,
)
from baselines.segmentation.config import SegmentationConfig
from baselines.segmentation.data import (
    CropDataset,
    FrameCache,
    FrameSplit,
    class_frequencies,
    class_map_for,
    collect_frames,
    inverse_frequency_weights,
)
from baselines.segmentation.evaluate import confusion_over
from baselines.segmentation.metrics import metrics_from_confusion
from baselines.segmentation.models import SegmentationModel, build_model
from baselines.segmentation.runtime import Runtime
from scenes.classes import ClassMap
from scenes.config import to_dict
from scenes.errors import ConfigError
from scenes.io import atomic_write_text, read_json, stable_hash, write_json
from scenes.manifest import build_manifest

log = logging.getLogger(__name__)

#: Config keys that may change between a run and its resume (they do not change results).
_RESUME_FREE = ("progress", "num_workers")


def config_hash(cfg: SegmentationConfig) -> str:
    d = to_dict(cfg)
    for k in _RESUME_FREE:
        d["train"].pop(k, None)
    d.pop("out_dir", None)
    return stable_hash(d)


def _epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1, dtype=np.uint64)[0] >> 1)


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: SegmentationConfig, total_steps: int
                   ) -> torch.optim.lr_scheduler.LRScheduler:
    """Linear warm-up over ``warmup_fraction`` of the steps, then poly or cosine decay to 0."""
    from transformers import (
        get_cosine_schedule_with_warmup,
        get_polynomial_decay_schedule_with_warmup,
    )

    warm = int(round(cfg.train.warmup_fraction * total_steps))
    if cfg.train.schedule == "cosine":
        return get_cosine_schedule_with_warmup(optimizer, warm, total_steps)
    return get_polynomial_decay_schedule_with_warmup(optimizer, warm, total_steps, lr_end=0.0,
                                                     power=cfg.train.poly_power)


@dataclass
class EpochRecord:
    """One row of ``metrics.csv``."""

    epoch: int
    step: int
    train_loss: float
    lr: float
    val_miou: float | None
    val_pixel_accuracy: float | None
    seconds: float
    val_iou: dict[str, float | None] = field(default_factory=dict)
    cpu_seconds: float = 0.0
    """Process CPU time (user + system, all threads) of the epoch: comparable across machine
    load, unlike ``seconds`` (wall clock)."""


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or stopped) training run left behind."""

    run_dir: Path
    epochs_done: int
    best_epoch: int
    best_val_miou: float | None
    best_checkpoint: Path
    last_checkpoint: Path
    history: tuple[EpochRecord, ...]
    weights_init: dict[str, Any]
    resumed_from: int | None = None


class Trainer:
    """Fit a segmenter on ``split.train``, validate on ``split.val``, checkpoint every epoch.

    Args:
        cfg: the resolved config.
        split: labelled frames; ``None`` reads them from ``cfg.data`` (flights, block split).
        class_map: classes; ``None`` = ``cfg.data.classes`` or the paper's nine.
        run_dir: output folder; ``None`` = ``cfg.out_dir``.
        use_accelerate: force (True) / forbid (False) accelerate; None = use it when installed.
    """

    def __init__(self, cfg: SegmentationConfig, split: FrameSplit | None = None, *,
                 class_map: ClassMap | None = None, run_dir: str | Path | None = None,
                 use_accelerate: bool | None = None) -> None:
        self.cfg = cfg
        self.class_map = class_map or class_map_for(cfg.data)
        self.split = split if split is not None else collect_frames(cfg.data, self.class_map)
        self.run_dir = Path(run_dir) if run_dir is not None else Path(cfg.out_dir)
        self.ckpt_root = self.run_dir / "checkpoints"
        self.rt = Runtime(cfg.train.precision, use_accelerate)
        nc = len(self.class_map)
        self.train_cache = FrameCache(self.split.train, nc)
        t = cfg.train
        self.dataset = CropDataset(self.train_cache, t.crop_size, t.crops_per_frame, cfg.augment, t.seed)
        self.model: SegmentationModel = build_model(cfg.model, nc, self.class_map.names, seed=t.seed)
        self.weights_init = self.model.weights_report.to_dict()
        self.class_weights = self._class_weights()
        decay: list[torch.nn.Parameter] = []
        no_decay: list[torch.nn.Parameter] = []
        for n, p in self.model.named_parameters():
            (no_decay if p.ndim <= 1 or n.endswith(".bias") else decay).append(p)
        opt = torch.optim.AdamW([{"params": decay, "weight_decay": t.weight_decay},
                                 {"params": no_decay, "weight_decay": 0.0}], lr=t.lr)
        self.net, self.optimizer = self.rt.prepare(self.model, opt)
        self.batches_per_epoch = self._n_batches()
        self.steps_per_epoch = math.ceil(self.batches_per_epoch / t.grad_accum)
        self.total_steps = self.steps_per_epoch * t.epochs
        self.scheduler = make_scheduler(self.optimizer, cfg, self.total_steps)
        self.history: list[EpochRecord] = []
        self.best_epoch = 0
        self.best_miou: float | None = None
        self.step = 0
        self.epoch = 0

    # ------------------------------------------------------------ setup helpers
    def _class_weights(self) -> torch.Tensor | None:
        if self.cfg.train.class_weights == "none":
            return None
        counts = class_frequencies(self.train_cache, self.class_map.ignore_index)
        w = inverse_frequency_weights(counts, self.cfg.train.class_weight_max)
        if self.rt.is_main:
            write_json(self.run_dir / "class_weights.json", {
                "method": "inverse_frequency", "max_weight": self.cfg.train.class_weight_max,
                "class_names": self.class_map.names, "pixel_counts": counts, "weights": w})
        return torch.tensor(w, dtype=torch.float32, device=self.rt.device)

    def _n_batches(self) -> int:
        n = len(self.dataset) // (self.cfg.train.batch_size * self.rt.world)
        if n == 0:
            raise ConfigError(
                f"{len(self.dataset)} crops per epoch give no full batch of "
                f"{self.cfg.train.batch_size} x {self.rt.world} process(es).", key="train.batch_size",
                fix="lower train.batch_size or raise train.crops_per_frame")
        cap = self.cfg.train.max_steps_per_epoch
        return min(n, cap * self.cfg.train.grad_accum) if cap else n

    def _epoch_batches(self, epoch: int) -> list[list[int]]:
        """This process's batches of epoch ``epoch`` (same shuffle on every process)."""
        bs, world = self.cfg.train.batch_size, self.rt.world
        order = np.random.default_rng([self.cfg.train.seed, epoch, 1]).permutation(len(self.dataset))
        batches = [order[i: i + bs].tolist() for i in range(0, len(order) - bs + 1, bs)]
        return batches[self.rt.rank:: world][: self.batches_per_epoch]

    # ------------------------------------------------------------ resume
    def _resume(self) -> int | None:
        ckpt = last_checkpoint(self.ckpt_root)
        if ckpt is None:
            return None
        state = read_json(ckpt / "state.json", "checkpoint state")
        if state.get("config_hash") != config_hash(self.cfg):
            raise ConfigError(
                f"{self.run_dir} holds a checkpoint of a different configuration "
                f"(hash {state.get('config_hash')} vs {config_hash(self.cfg)}).", key="out_dir",
                fix="use a new out_dir, or pass --no-resume to start over there")
        from safetensors.torch import load as st_load

        weights = st_load((ckpt / "model.safetensors").read_bytes())
        self.rt.unwrap(self.net).load_state_dict(weights)
        opt_state = torch.load(io.BytesIO((ckpt / "optimizer.pt").read_bytes()),
                               map_location=self.rt.device, weights_only=True)
        self.optimizer.load_state_dict(opt_state["optimizer"])
        self.rt.load_scaler_state(opt_state.get("scaler"))
        self.scheduler.load_state_dict(state["scheduler"])
        restore_rng_states(state["rng"])
        self.epoch, self.step = int(state["epoch"]), int(state["step"])
        self.best_epoch = int(state["best_epoch"])
        self.best_miou = state["best_val_miou"]
        self.history = [EpochRecord(**r) for r in state["history"]]
        log.info("resumed from %s (epoch %d, step %d)", ckpt, self.epoch, self.step)
        return self.epoch

    # ------------------------------------------------------------ one epoch
    def _loss(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        ign = self.class_map.ignore_index
        if not bool((target != ign).any()):
            return logits.sum() * 0.0  # all ignored: no signal, keep the graph
        return F.cross_entropy(logits.float(), target, weight=self.class_weights, ignore_index=ign)

    def _train_epoch(self, epoch: int) -> tuple[float, float]:
        t = self.cfg.train
        self.dataset.epoch = epoch
        torch.manual_seed(_epoch_seed(t.seed, epoch))
        batches = self._epoch_batches(epoch)
        loader = torch.utils.data.DataLoader(self.dataset, batch_sampler=batches,
                                             num_workers=t.num_workers)
        self.net.train()
        self.optimizer.zero_grad(set_to_none=True)
        total, count = 0.0, 0
        bar = tqdm(loader, total=len(batches), desc=f"epoch {epoch}/{t.epochs}", unit="batch",
                   disable=not (t.progress and self.rt.is_main), dynamic_ncols=True)
        n = len(batches)
        for i, (images, masks) in enumerate(bar):
            group_start = (i // t.grad_accum) * t.grad_accum
            group_len = min(t.grad_accum, n - group_start)
            last_in_group = (i - group_start) == group_len - 1
            images, masks = images.to(self.rt.device), masks.to(self.rt.device)
            with self.rt.no_sync(self.net, active=not last_in_group):
                with self.rt.autocast():
                    logits = self.net(images)
                loss = self._loss(logits, masks)
                self.rt.backward(loss / group_len)
            if last_in_group:
                if t.grad_clip:
                    self.rt.clip(self.net, self.optimizer, t.grad_clip)
                self.rt.step(self.optimizer)
                self.scheduler.step()
                self.optimizer.zero_grad(set_to_none=True)
                self.step += 1
            total += float(loss.detach())
            count += 1
            bar.set_postfix(loss=f"{total / count:.4f}", lr=f"{self.scheduler.get_last_lr()[0]:.2e}")
        bar.close()
        sums = self.rt.reduce_sum(torch.tensor([total, float(count)], dtype=torch.float64))
        mean = float(sums[0]) / max(float(sums[1]), 1.0)
        return mean, float(self.scheduler.get_last_lr()[0])

    def _validate(self) -> tuple[float | None, float | None, dict[str, float | None]]:
        val = self.split.val
        if not val:
            return None, None, {}
        mine = val[self.rt.rank:: self.rt.world]
        model = self.rt.unwrap(self.net)
        assert isinstance(model, SegmentationModel)
        conf = confusion_over(model, mine, self.cfg.infer, window=self.cfg.train.crop_size,
                              device=self.rt.device, progress=self.cfg.train.progress and self.rt.is_main,
                              desc="validate")
        conf_t = self.rt.reduce_sum(torch.from_numpy(conf).to(torch.float64))
        m = metrics_from_confusion(conf_t.cpu().numpy().astype(np.int64), self.class_map.names)
        ious = {n: (None if np.isnan(v) else float(v)) for n, v in zip(m.class_names, m.iou, strict=True)}
        return m.miou, m.pixel_accuracy, ious

    # ------------------------------------------------------------ outputs
    def _write_history(self) -> None:
        rows = [to_dict(r) for r in self.history]
        write_json(self.run_dir / "metrics.json", {"epochs": rows})
        cols = ["epoch", "step", "train_loss", "lr", "val_miou", "val_pixel_accuracy", "seconds",
                "cpu_seconds"]
        cols += [f"val_iou_{n}" for n in self.class_map.names]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        for r in self.history:
            w.writerow([r.epoch, r.step, f"{r.train_loss:.6f}", f"{r.lr:.6e}",
                        "" if r.val_miou is None else f"{r.val_miou:.6f}",
                        "" if r.val_pixel_accuracy is None else f"{r.val_pixel_accuracy:.6f}",
                        f"{r.seconds:.2f}", f"{r.cpu_seconds:.2f}"]
                       + ["" if r.val_iou.get(n) is None else f"{r.val_iou[n]:.6f}"
                          for n in self.class_map.names])
        atomic_write_text(self.run_dir / "metrics.csv", buf.getvalue())

    def _checkpoint(self, epoch: int) -> Path:
        state = {"epoch": epoch, "step": self.step, "config_hash": config_hash(self.cfg),
                 "scheduler": self.scheduler.state_dict(), "rng": rng_states(),
                 "seeds": {"train": self.cfg.train.seed, "epoch_torch_seed": _epoch_seed(
                     self.cfg.train.seed, epoch)},
                 "best_epoch": self.best_epoch, "best_val_miou": self.best_miou,
                 "history": [to_dict(r) for r in self.history]}
        opt_state = {"optimizer": self.optimizer.state_dict(), "scaler": self.rt.scaler_state()}
        model = self.rt.unwrap(self.net)
        assert isinstance(model, SegmentationModel)
        meta = model_meta(model, self.class_map, self.cfg.train.crop_size, self.cfg.infer)
        meta["weights_init"] = self.weights_init
        return save_checkpoint(self.ckpt_root, epoch, model, opt_state, state, meta,
                               keep_last=self.cfg.train.keep_last, best_epoch=self.best_epoch or None)

    def manifest(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        weights = self.weights_init
        warnings_ = [weights["warning"]] if weights.get("warning") else []
        return build_manifest(
            self.cfg, seeds={"train": self.cfg.train.seed, "split": self.cfg.data.split.seed},
            model_ids={"segmentation": self.cfg.model.pretrained
                       or f"{self.cfg.model.family}:{self.cfg.model.variant if self.cfg.model.family == 'segformer' else self.cfg.model.arch}"},
            extra={"stage": "segment.train", "weights_init": weights, "warnings": warnings_,
                   "split": self.split.ids(), "device": str(self.rt.device),
                   "precision": self.rt.precision, "runtime": self.rt.backend,
                   "world_size": self.rt.world, "n_parameters": self.model.n_parameters(),
                   "config_hash_resume": config_hash(self.cfg),
                   "batches_per_epoch": self.batches_per_epoch, "total_steps": self.total_steps,
                   **(extra or {})})

    # ------------------------------------------------------------ main loop
    def fit(self, *, resume: bool = True, stop_after_epoch: int | None = None) -> TrainResult:
        """Train to ``cfg.train.epochs`` (resuming from the last checkpoint when ``resume``).

        ``stop_after_epoch`` ends the run after that epoch's checkpoint, as a kill would
        (tests use it to check that resuming reproduces an uninterrupted run).
        """
        resumed = self._resume() if resume else None
        if self.rt.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_json(self.run_dir / "manifest.json", self.manifest({"resumed_from_epoch": resumed}))
        for epoch in range(self.epoch + 1, self.cfg.train.epochs + 1):
            t0, c0 = time.perf_counter(), time.process_time()
            loss, lr = self._train_epoch(epoch)
            if epoch >= min(self.cfg.train.val_from, self.cfg.train.epochs):
                miou, acc, ious = self._validate()
            else:
                miou, acc, ious = None, None, {}
            self.history.append(EpochRecord(epoch, self.step, loss, lr, miou, acc,
                                            time.perf_counter() - t0, ious,
                                            time.process_time() - c0))
            if not self.split.val:  # nothing to select on: the latest epoch is the "best"
                self.best_epoch, self.best_miou = epoch, None
            elif miou is not None and not math.isnan(miou) and (
                    self.best_miou is None or miou > self.best_miou):
                self.best_epoch, self.best_miou = epoch, miou
            elif self.best_epoch == 0:
                self.best_epoch = epoch
            self.epoch = epoch
            if self.rt.is_main:
                self._checkpoint(epoch)
                mark_best(self.ckpt_root, self.best_epoch, self.best_miou)
                self._write_history()
                log.info("epoch %d: loss %.4f val mIoU %s", epoch, loss,
                         "n/a" if miou is None else f"{miou:.4f}")
            self.rt.wait()
            if stop_after_epoch is not None and epoch >= stop_after_epoch:
                break
        return TrainResult(self.run_dir, self.epoch, self.best_epoch, self.best_miou,
                           self.ckpt_root / f"epoch_{self.best_epoch:04d}",
                           self.ckpt_root / f"epoch_{self.epoch:04d}", tuple(self.history),
                           self.weights_init, resumed)


def train_segmentation(cfg: SegmentationConfig, *, resume: bool = True,
                       split: FrameSplit | None = None, evaluate_test: bool = True,
                       stop_after_epoch: int | None = None) -> tuple[TrainResult, dict[str, Any] | None]:
    """Train per ``cfg``; then evaluate the best checkpoint on the test frames (when any).

    Returns the training result and the test metrics dict (``None`` without test frames),
    which is also written to ``RUN/eval_test/``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    trainer = Trainer(cfg, split)
    result = trainer.fit(resume=resume, stop_after_epoch=stop_after_epoch)
    timing = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
    test_metrics = None
    if evaluate_test and trainer.split.test and result.epochs_done == cfg.train.epochs \
            and trainer.rt.is_main:
        from baselines.segmentation.checkpoint import load_segmenter
        from baselines.segmentation.evaluate import evaluate_samples, write_eval_report

        seg = load_segmenter(result.run_dir, "best", device=trainer.rt.device)
        m = evaluate_samples(seg.model, trainer.split.test, seg.class_map.names, cfg.infer,
                             window=cfg.train.crop_size, device=trainer.rt.device,
                             progress=cfg.train.progress)
        test_metrics = {**m.to_dict(), "checkpoint": str(seg.path),
                        "frames": [s.name for s in trainer.split.test]}
        write_eval_report(m, result.run_dir / "eval_test", {"checkpoint": str(seg.path),
                                                            "frames": test_metrics["frames"]})
        timing["total_wall_s"] = time.perf_counter() - t0
        timing["total_cpu_s"] = time.process_time() - c0
        test_metrics["timing"] = timing
        man = trainer.manifest({"test_miou": m.miou, "test_pixel_accuracy": m.pixel_accuracy,
                                "best_epoch": result.best_epoch, "best_val_miou": result.best_val_miou,
                                "timing_this_process": timing})
        write_json(result.run_dir / "manifest.json", man)
    return result, test_metrics


def with_overrides(cfg: SegmentationConfig, **train: Any) -> SegmentationConfig:
    """``cfg`` with some ``train`` fields replaced (tests, CLI flags)."""
    return replace(cfg, train=replace(cfg.train, **train))
