"""`udav segment {train,eval,predict}`: the segmentation baseline (thin wrappers).

    udav segment train --config baselines/segmentation/configs/segformer-small.yaml \\
        --flight runs/sample_flight --out runs/seg-small
    udav segment eval --run runs/seg-small                 # held-out frames of the run's split
    udav segment predict --run runs/seg-small --flight runs/sample_flight --frames test \\
        --out runs/seg-small/pred

Several GPUs: ``accelerate launch --multi_gpu --num_processes N -m pipeline.cli segment train
--config ...``; several CPU processes (gloo): ``torchrun --standalone --nproc_per_node N -m
pipeline.cli segment train ...``.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

from pipeline.guard import Output, guard_outputs
from scenes.errors import ConfigError


def _config(args: argparse.Namespace) -> Any:
    from baselines.segmentation.config import example_config_path, load_segmentation_config

    overrides: dict[str, Any] = {}
    for item in args.set or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}.", key=item)
        import yaml

        overrides[key.strip()] = yaml.safe_load(raw)
    path = Path(args.config)
    if not path.is_file() and not path.suffix:
        path = example_config_path(args.config)
    cfg = load_segmentation_config(path, overrides)
    cfg = _with_flights(cfg, getattr(args, "flight", None))
    if getattr(args, "out", None):
        cfg = replace(cfg, out_dir=Path(args.out).resolve())
    if getattr(args, "epochs", None):
        cfg = replace(cfg, train=replace(cfg.train, epochs=args.epochs))
    if getattr(args, "no_progress", False):
        cfg = replace(cfg, train=replace(cfg.train, progress=False))
    return cfg


def _with_flights(cfg: Any, flights: list[str] | None) -> Any:
    """``cfg`` with its flights replaced by ``flights`` (split settings of its first flight kept)."""
    from baselines.segmentation.config import FlightSpec

    if not flights:
        return cfg
    template = cfg.data.flights[0] if cfg.data.flights else FlightSpec(path=Path("."))
    specs = tuple(replace(template, path=Path(p).resolve(), test_frames=None, val_frames=None)
                  for p in flights)
    return replace(cfg, data=replace(cfg.data, flights=specs))


def _train(args: argparse.Namespace) -> int:
    from baselines.segmentation.train import train_segmentation

    cfg = _config(args)
    with guard_outputs([Output(Path(cfg.out_dir), "dir", "training run folder")]):
        result, test = train_segmentation(cfg, resume=not args.no_resume)
    if int(os.environ.get("RANK", "0")) != 0:  # other DDP processes: the main one reports
        return 0
    print(f"trained {result.epochs_done} epochs -> {result.run_dir}")
    if result.weights_init.get("warning"):
        print(f"warning: {result.weights_init['warning']}")
    best = "n/a" if result.best_val_miou is None else f"{result.best_val_miou:.4f}"
    print(f"best epoch {result.best_epoch} (val mIoU {best}): {result.best_checkpoint}")
    if test is not None:
        print(f"test mIoU {test['miou']:.4f}  pixel accuracy {test['pixel_accuracy']:.4f} "
              f"over {len(test['frames'])} frames -> {result.run_dir / 'eval_test'}")
        tm = test["timing"]
        print(f"time (this process, training + test evaluation): {tm['total_wall_s']:.0f} s wall, "
              f"{tm['total_cpu_s']:.0f} s CPU")
    return 0


def _run_config(run: Path) -> Any:
    from baselines.segmentation.config import SegmentationConfig
    from scenes.config import from_dict
    from scenes.io import read_json

    man = read_json(run / "manifest.json", "segmentation run manifest")
    return from_dict(SegmentationConfig, man["config"], path=run / "manifest.json")


def _eval(args: argparse.Namespace) -> int:
    from baselines.segmentation.checkpoint import load_segmenter
    from baselines.segmentation.data import collect_frames
    from baselines.segmentation.evaluate import evaluate_samples, write_eval_report

    cfg = _config(args) if args.config else _with_flights(_run_config(Path(args.run)), args.flight)
    seg = load_segmenter(args.run, args.which)
    split = collect_frames(cfg.data, seg.class_map)
    samples = getattr(split, args.split)
    m = evaluate_samples(seg.model, samples, seg.class_map.names, cfg.infer, window=seg.crop_size,
                         progress=not args.no_progress)
    out = Path(args.out) if args.out else Path(args.run) / f"eval_{args.split}"
    write_eval_report(m, out, {"checkpoint": str(seg.path), "split": args.split,
                               "frames": [s.name for s in samples]})
    print(f"{args.split}: mIoU {m.miou:.4f}  pixel accuracy {m.pixel_accuracy:.4f} over "
          f"{len(samples)} frames -> {out}")
    for name, v in zip(m.class_names, m.iou, strict=True):
        print(f"  {name:12s} {'absent' if v != v else f'{v:.4f}'}")
    return 0


def _predict(args: argparse.Namespace) -> int:
    from baselines.segmentation.checkpoint import load_segmenter
    from baselines.segmentation.config import InferConfig
    from baselines.segmentation.infer import predict_images
    from scenes.flight import read_flight
    from scenes.io import file_hash, to_jsonable

    infer = None
    if args.mode:
        infer = InferConfig(mode=args.mode, window=args.window, stride=args.stride)
    seg = load_segmenter(args.run, args.which, infer=infer)
    flight = read_flight(args.flight)
    ids = _frame_ids(args, flight)
    frames = [flight.sequence.frame(f) for f in ids]
    producer = {"checkpoint": str(seg.path), "weights_hash": file_hash(seg.path / "model.safetensors"),
                "infer": seg.infer, "flight": flight.name}
    done = predict_images(seg.model, ((f"{flight.name}/{fr.frame_id}", fr.load_rgb()) for fr in frames),
                          Path(args.out), seg.class_map, seg.infer, window=seg.crop_size,
                          producer=to_jsonable(producer),
                          progress=not args.no_progress, save_overlays=not args.no_overlays)
    print(f"predicted {len(done)} frames of {flight.name} -> {args.out}")
    return 0


def _frame_ids(args: argparse.Namespace, flight: Any) -> list[str]:
    if args.frames == "all":
        return list(flight.frame_ids)
    if args.frames == "labelled":
        return [f for f in flight.frame_ids if flight.label_path(f) is not None]
    if args.frames in ("test", "val", "train"):
        from baselines.segmentation.data import collect_frames

        cfg = _run_config(Path(args.run))
        spec = next((s for s in cfg.data.flights if Path(s.path).resolve() == Path(args.flight).resolve()),
                    None)
        if spec is None:
            raise ConfigError(f"flight {args.flight} is not one the run was trained with, so it has "
                              f"no {args.frames!r} split.", key="--frames",
                              fix="use --frames all|labelled|ID,ID,...")
        split = collect_frames(replace(cfg.data, flights=(spec,)))
        return [s.name.split("/", 1)[1] for s in getattr(split, args.frames)]
    ids = [f.strip() for f in args.frames.split(",") if f.strip()]
    known = set(flight.frame_ids)
    bad = [f for f in ids if f not in known]
    if bad:
        raise ConfigError(f"frame {bad[0]!r} is not in {args.flight}/frames.csv.", key="--frames")
    return ids


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("segment", help="train / evaluate / run the SegFormer (or smp) "
                            "segmentation baseline")
    cmds = parser.add_subparsers(dest="segment_command", metavar="ACTION")

    def common_cfg(p: argparse.ArgumentParser, required: bool) -> None:
        p.add_argument("--config", required=required,
                       help="YAML config, or a shipped example name (segformer-small, segformer-b5, "
                       "unet-resnet18)")
        p.add_argument("--flight", action="append", metavar="DIR",
                       help="flight folder(s), replacing the config's data.flights (repeatable)")
        p.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override a config value, e.g. --set train.lr=0.001")
        p.add_argument("--no-progress", action="store_true", help="no progress bars")

    t = cmds.add_parser("train", help="train; checkpoints every epoch, resumes a killed run")
    common_cfg(t, True)
    t.add_argument("--out", help="run folder (default: the config's out_dir)")
    t.add_argument("--epochs", type=int, help="override train.epochs")
    t.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints in --out")
    t.set_defaults(func=_train)

    e = cmds.add_parser("eval", help="mIoU, per-class IoU, confusion matrix on held-out frames")
    common_cfg(e, False)
    e.add_argument("--run", required=True, help="run folder (or a checkpoint folder with --config)")
    e.add_argument("--which", default="best", choices=("best", "last"))
    e.add_argument("--split", default="test", choices=("test", "val", "train"))
    e.add_argument("--out", help="report folder (default RUN/eval_<split>)")
    e.set_defaults(func=_eval)

    p = cmds.add_parser("predict", help="class masks, probabilities (uint8 NPZ) and overlays")
    p.add_argument("--run", required=True, help="run folder or checkpoint folder")
    p.add_argument("--which", default="best", choices=("best", "last"))
    p.add_argument("--flight", required=True, help="flight folder")
    p.add_argument("--frames", default="all",
                   help="all | labelled | test | val | train | comma-separated frame ids")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--mode", choices=("slide", "resize", "whole"), help="override inference mode")
    p.add_argument("--window", type=int, help="sliding-window size (px)")
    p.add_argument("--stride", type=int, help="sliding-window stride (px)")
    p.add_argument("--no-overlays", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_predict, outputs=lambda a: [Output(Path(a.out), "dir", "prediction folder")])
    parser.set_defaults(func=lambda args: parser.print_help() or 0)
