"""QLoRA fine-tuning of Qwen2.5-VL on PathGuides, sequentially D1 -> D2 (paper Sec. "Fine-Tuning Setup").

- :mod:`vlm.finetune.recipe`: the typed config with the paper's defaults and :func:`check_config`.
- :mod:`vlm.finetune.views` / :mod:`vlm.finetune.dataset`: PathGuide queries -> chat samples
  (I1, I2, Prompt 1, the JSON answer) with answer-only labels, and their statistics.
- :mod:`vlm.finetune.train`: the resumable (Q)LoRA loop (accelerate), checkpoints, adapters.
- :mod:`vlm.finetune.evaluate`: the evaluation hook and the comparison table rows.
- :mod:`vlm.finetune.run`: :func:`run_finetune`, what ``udav finetune`` calls.

Heavy dependencies (torch, transformers, peft, accelerate) are imported lazily.
"""

from vlm.finetune.recipe import ConfigError, FinetuneConfig, check_config, load_finetune_config

__all__ = ["ConfigError", "FinetuneConfig", "check_config", "load_finetune_config"]
