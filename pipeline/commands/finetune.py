"""`udav finetune`: (Q)LoRA fine-tuning of Qwen2.5-VL on PathGuides, D1 -> D2, with evaluation.

Runs under ``accelerate launch`` too (``accelerate launch -m pipeline finetune --config C``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "finetune", help="QLoRA fine-tuning of Qwen2.5-VL on PathGuides (D1 -> D2) with evaluation",
        description="Build chat samples from the train-split PathGuides, train each stage of the "
        "config (resumes after a kill), evaluate zero-shot and after every stage on the held-out "
        "queries, and write OUT/finetune_table.{json,csv}. Example config: "
        "vlm/finetune/configs/qwen2.5-vl-7b-qlora.yaml.")
    p.add_argument("--config", required=True, type=Path, metavar="C.yaml", help="fine-tuning config")
    p.add_argument("--output-dir", type=Path, default=None, metavar="DIR",
                   help="override the config's output_dir")
    p.add_argument("--flight", action="append", default=[], metavar="NAME=DIR",
                   help="set the folder of the config's flight NAME (repeatable)")
    p.add_argument("--model", default=None, metavar="ID_OR_DIR", help="override the base model")
    p.add_argument("--stage", default=None, metavar="NAME",
                   help="train only this stage (its predecessors must have finished)")
    p.add_argument("--no-eval", action="store_true", help="skip the evaluation hook")
    p.add_argument("--check", action="store_true",
                   help="check the config and print the dataset statistics; no training")
    p.add_argument("--m", type=int, default=16, help="resampling points of the evaluation metrics")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vlm.finetune.recipe import is_main_process, load_finetune_config, with_overrides
    from vlm.finetune.run import describe_data, run_finetune

    overrides = {"output_dir": str(args.output_dir.resolve())} if args.output_dir else None
    cfg = load_finetune_config(args.config, overrides)
    if args.flight or args.model:
        cfg = with_overrides(cfg, flights=args.flight, model=args.model)
    if args.check:
        describe_data(cfg, config_path=args.config)
        print("config ok")
        return 0
    if args.stage is not None and args.stage not in {s.name for s in cfg.stages}:
        from scenes.errors import ConfigError

        raise ConfigError(f"no stage named {args.stage!r}; stages: {[s.name for s in cfg.stages]}.",
                          path=args.config, key="stages")
    from eval.metrics import score_pair

    m = args.m

    def score(pred_xy, ref_xy):  # type: ignore[no-untyped-def]
        return score_pair(pred_xy, ref_xy, m=m)

    from pipeline.guard import Output, guard_outputs

    with guard_outputs([Output(Path(cfg.output_dir), "dir", "fine-tuning folder")]):
        result = run_finetune(cfg, score_fn=score, only_stage=args.stage, evaluate=not args.no_eval,
                              config_path=args.config)
    if not is_main_process():  # under accelerate launch / torchrun rank 0 reports
        return 0
    if result.table_csv is not None:
        print(f"comparison table: {result.table_csv}")
    print(f"manifest: {result.manifest}")
    return 0
