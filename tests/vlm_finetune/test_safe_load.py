"""Code from data: resume never unpickles code or follows a pointer out of its folder
(issue 29, item 10).

The fine-tuning resume reads ``checkpoints/latest`` and ``torch.load``s ``optimizer.pt`` and
``scheduler.pt`` from the folder it names; the segmentation trainer follows
``last.json``/``best.json``. A planted run folder must be refused with one line, and a
pickle with a ``__reduce__`` must not run.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import torch

from scenes.errors import DataFormatError
from vlm.finetune import train as ft


class _Planted:
    """Unpickling this writes ``marker`` (what a planted ``optimizer.pt`` could do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _one_line(err: BaseException) -> str:
    text = str(err)
    assert "\n" not in text.strip(), text
    return text


def _optim() -> tuple[torch.optim.Optimizer, Any]:
    p = torch.nn.Parameter(torch.zeros(4))
    opt = torch.optim.AdamW([p], lr=1e-3, betas=(0.9, 0.999))
    cfg: Any = SimpleNamespace(optim=SimpleNamespace(scheduler="cosine", warmup_ratio=0.25))
    sched = ft.make_scheduler(opt, cfg, 8)
    p.grad = torch.ones(4)
    opt.step()
    sched.step()
    return opt, sched


@pytest.fixture
def checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A real checkpoint written by ``save_checkpoint`` (the adapter state stubbed)."""
    import peft.utils

    monkeypatch.setattr(ft, "_trainable_state", lambda model: {"w": torch.ones(2)})
    monkeypatch.setattr(peft.utils, "set_peft_model_state_dict", lambda model, state: None)
    opt, sched = _optim()
    root = tmp_path / "stage" / "checkpoints"
    return ft.save_checkpoint(root, 1, None, opt, sched, {"step": 1, "key": "k", "rows": []}, keep=2)


def test_real_checkpoint_resumes_with_weights_only(checkpoint: Path) -> None:
    root = checkpoint.parent
    assert ft.latest_checkpoint(root) == checkpoint
    opt, sched = _optim()
    fresh_opt, fresh_sched = _optim()
    state = ft.load_checkpoint(checkpoint, None, fresh_opt, fresh_sched)
    assert state["step"] == 1
    assert fresh_sched.state_dict() == sched.state_dict()
    assert torch.equal(fresh_opt.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])


@pytest.mark.parametrize("planted", ["optimizer.pt", "scheduler.pt"])
def test_pickled_code_in_a_state_file_is_refused(checkpoint: Path, tmp_path: Path,
                                                  planted: str) -> None:
    marker = tmp_path / "marker.txt"
    torch.save({"state": {}, "param_groups": [], "x": _Planted(marker)}, checkpoint / planted)
    opt, sched = _optim()
    with pytest.raises(Exception) as info:  # noqa: PT011 -- the type is checked below
        ft.load_checkpoint(checkpoint, None, opt, sched)
    assert not marker.exists(), "unpickling ran the planted code"
    assert isinstance(info.value, DataFormatError), info.value
    text = _one_line(info.value)
    assert planted in text and "refused" in text


@pytest.mark.parametrize("pointer", ["../outside", "{outside}", "step-000001/../../outside",
                                     "sub/step-000001", "..", ""])
def test_latest_pointer_out_of_the_folder_is_refused(checkpoint: Path, tmp_path: Path,
                                                     pointer: str) -> None:
    root = checkpoint.parent
    outside = root.parent / "outside"  # a complete-looking checkpoint outside checkpoints/
    outside.mkdir()
    (outside / "trainer_state.json").write_text("{}")
    (root / "sub").mkdir()
    (root / "sub" / "step-000001").mkdir()
    (root / "sub" / "step-000001" / "trainer_state.json").write_text("{}")
    (root / "latest").write_text(pointer.format(outside=outside.resolve()) + "\n")
    with pytest.raises(DataFormatError) as info:
        ft.latest_checkpoint(root)
    text = _one_line(info.value)
    assert "latest" in text and "Fix:" in text


def test_latest_pointer_to_a_missing_folder_or_a_link_out_is_refused(checkpoint: Path,
                                                                     tmp_path: Path) -> None:
    root = checkpoint.parent
    (root / "latest").write_text("step-000009\n")
    with pytest.raises(DataFormatError):
        ft.latest_checkpoint(root)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "trainer_state.json").write_text("{}")
    (root / "step-000010").symlink_to(outside, target_is_directory=True)
    (root / "latest").write_text("step-000010\n")
    with pytest.raises(DataFormatError) as info:
        ft.latest_checkpoint(root)
    _one_line(info.value)


def test_no_pointer_is_a_fresh_stage(tmp_path: Path) -> None:
    assert ft.latest_checkpoint(tmp_path / "checkpoints") is None


# ---------------------------------------------------------------- segmentation pointers


@pytest.mark.parametrize("name", ["last", "best"])
@pytest.mark.parametrize("target", ["../outside", "{outside}", "epoch_0001/../../outside"])
def test_segmentation_pointer_out_of_the_folder_is_refused(tmp_path: Path, name: str,
                                                            target: str) -> None:
    from baselines.segmentation.checkpoint import last_checkpoint, resolve_checkpoint

    run = tmp_path / "run"
    root = run / "checkpoints"
    (root / "epoch_0001").mkdir(parents=True)
    outside = run / "outside"
    outside.mkdir()
    for f in ("state.json", "model.safetensors", "model.json"):
        (outside / f).write_text("{}")
    (root / f"{name}.json").write_text(json.dumps({"epoch": 1, "dir": target.format(outside=outside)}))
    with pytest.raises(DataFormatError) as info:
        if name == "last":
            last_checkpoint(root)
        else:
            resolve_checkpoint(run, "best")
    assert "refusing" in _one_line(info.value)
