"""Device, mixed precision and multi-process plumbing: accelerate when installed, else plain torch.

Under ``accelerate launch`` (DDP) each process trains on its shard of every epoch's
batches; confusion matrices and losses are summed across processes. Autocast
(bf16 / fp16) is used on CUDA only; CPU runs are always fp32.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from torch import nn


def resolve_precision(precision: str, cuda: bool) -> str:
    """``no`` / ``bf16`` / ``fp16`` actually used (``auto``: bf16 if supported, else fp16; CPU: no)."""
    if not cuda:
        return "no"
    if precision == "auto":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return precision


class Runtime:
    """What the trainer needs from accelerate (or its plain-torch stand-in)."""

    def __init__(self, precision: str = "auto", use_accelerate: bool | None = None) -> None:
        cuda = torch.cuda.is_available()
        self.precision = resolve_precision(precision, cuda)
        self.acc: Any = None
        if use_accelerate is not False:
            try:
                from accelerate import Accelerator
            except ImportError:
                if use_accelerate:
                    raise
            else:
                self.acc = Accelerator(mixed_precision=self.precision, cpu=not cuda)
        if self.acc is not None:
            self.device = self.acc.device
            self.rank, self.world = self.acc.process_index, self.acc.num_processes
        else:
            self.device = torch.device("cuda" if cuda else "cpu")
            self.rank, self.world = 0, 1
        self._scaler = (torch.amp.GradScaler("cuda")
                        if self.acc is None and self.precision == "fp16" else None)

    @property
    def backend(self) -> str:
        return "accelerate" if self.acc is not None else "torch"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.precision)

    def prepare(self, model: nn.Module, optimizer: torch.optim.Optimizer
                ) -> tuple[nn.Module, torch.optim.Optimizer]:
        if self.acc is not None:
            return self.acc.prepare(model, optimizer)
        return model.to(self.device), optimizer

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        if self.acc is not None:
            return self.acc.autocast()
        if self.autocast_dtype is not None:
            return torch.autocast("cuda", dtype=self.autocast_dtype)
        return contextlib.nullcontext()

    def backward(self, loss: torch.Tensor) -> None:
        if self.acc is not None:
            self.acc.backward(loss)
        elif self._scaler is not None:
            self._scaler.scale(loss).backward()
        else:
            loss.backward()

    def clip(self, model: nn.Module, optimizer: torch.optim.Optimizer, max_norm: float) -> None:
        if self.acc is not None:
            self.acc.clip_grad_norm_(model.parameters(), max_norm)
            return
        if self._scaler is not None:
            self._scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        if self._scaler is not None:
            self._scaler.step(optimizer)
            self._scaler.update()
        else:
            optimizer.step()

    @contextlib.contextmanager
    def no_sync(self, model: nn.Module, active: bool) -> Iterator[None]:
        """Skip DDP's gradient all-reduce on accumulation micro-steps."""
        if active and self.acc is not None and self.world > 1:
            with self.acc.no_sync(model):
                yield
        else:
            yield

    def reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.acc is not None and self.world > 1:
            return self.acc.reduce(t.to(self.device), reduction="sum")
        return t

    def unwrap(self, model: nn.Module) -> nn.Module:
        return self.acc.unwrap_model(model) if self.acc is not None else model

    def wait(self) -> None:
        if self.acc is not None:
            self.acc.wait_for_everyone()

    def scaler_state(self) -> dict[str, Any] | None:
        scaler = self.acc.scaler if self.acc is not None else self._scaler
        return scaler.state_dict() if scaler is not None else None

    def load_scaler_state(self, state: dict[str, Any] | None) -> None:
        scaler = self.acc.scaler if self.acc is not None else self._scaler
        if scaler is not None and state:
            scaler.load_state_dict(state)
