"""Segmentation throughput: SegFormer b0/b2/b5 (transformers) vs smp Unet, training and inference.

Each model runs in its own subprocess so the peak memory of one does not hide another's
(CPU: peak RSS from ``resource.getrusage``; GPU: ``torch.cuda.max_memory_allocated``).
Training = one AdamW step (forward, cross-entropy, backward, step) on random crops
through the toolkit's :class:`SegmentationModel` wrapper (normalisation and padding
included); inference = a no-grad forward of full frames. Medians over ``--reps``
timed repetitions after one warm-up. Ratios are against smp Unet-resnet18 (the peer
family) in the same run.

    python benchmarks/segmentation.py                     # CPU quick (+ GPU when available)
    python benchmarks/segmentation.py --models b0 unet --reps 5 --train-crop 512

Writes ``benchmarks/results/segmentation.json`` and ``segmentation.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

MODELS: dict[str, dict[str, Any]] = {
    "b0": {"family": "segformer", "variant": "b0"},
    "b2": {"family": "segformer", "variant": "b2"},
    "b5": {"family": "segformer", "variant": "b5"},
    "unet": {"family": "smp", "arch": "Unet", "encoder_name": "resnet18"},
}
PEER = "unet"


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def run_one(name: str, device: str, train_crop: int, train_batch: int, infer_hw: tuple[int, int],
            reps: int, num_classes: int = 9) -> dict[str, Any]:
    """Time one model on one device; returns a JSON-able dict."""
    import torch

    from baselines.segmentation.config import ModelConfig
    from baselines.segmentation.models import build_model

    torch.manual_seed(0)
    rss0 = _rss_mib()
    model = build_model(ModelConfig(**MODELS[name]), num_classes, seed=0).to(device)
    n_params = model.n_parameters()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    gen = torch.Generator(device="cpu").manual_seed(0)
    x = torch.rand(train_batch, 3, train_crop, train_crop, generator=gen).to(device)
    y = torch.randint(0, num_classes, (train_batch, train_crop, train_crop), generator=gen).to(device)
    cuda = device.startswith("cuda")
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else None

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize()

    def train_step() -> None:
        if amp is not None:
            with amp:
                logits = model(x)
        else:
            logits = model(x)
        loss = torch.nn.functional.cross_entropy(logits.float(), y)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    if cuda:
        torch.cuda.reset_peak_memory_stats()
    model.train()
    times = []
    for i in range(reps + 1):
        sync()
        t = time.perf_counter()
        train_step()
        sync()
        if i:
            times.append(time.perf_counter() - t)
    train_s = statistics.median(times)
    train_peak = torch.cuda.max_memory_allocated() / 2**20 if cuda else _rss_mib() - rss0

    model.eval()
    xi = torch.rand(1, 3, *infer_hw, generator=gen).to(device)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    times = []
    with torch.no_grad():
        for i in range(reps + 1):
            sync()
            t = time.perf_counter()
            if amp is not None:
                with amp:
                    model(xi)
            else:
                model(xi)
            sync()
            if i:
                times.append(time.perf_counter() - t)
    infer_s = statistics.median(times)
    infer_peak = torch.cuda.max_memory_allocated() / 2**20 if cuda else _rss_mib() - rss0
    return {"model": name, "device": device, "params_m": n_params / 1e6,
            "train_crop": train_crop, "train_batch": train_batch,
            "train_step_s": train_s, "train_images_per_s": train_batch / train_s,
            "train_peak_mib": train_peak, "infer_hw": list(infer_hw), "infer_s": infer_s,
            "infer_images_per_s": 1.0 / infer_s, "infer_peak_mib": infer_peak,
            "precision": "bf16 autocast" if cuda else "fp32",
            "peak_memory": "torch.cuda.max_memory_allocated" if cuda else "RSS growth (ru_maxrss)"}


def _markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = ["# Segmentation throughput", "",
             f"{meta['platform']}; torch {meta['torch']}, transformers {meta['transformers']}, "
             f"smp {meta['smp']}; {meta['threads']} CPU threads; load average at start "
             f"{meta['load_average_start'][0]:.1f} (other work on the machine slows CPU numbers). "
             f"Medians of {meta['reps']} steps. "
             f"Ratios: images/s relative to smp {PEER} on the same device.", "",
             "| model | device | params (M) | train crop x batch | train img/s | x peer | train peak MiB "
             "| infer HxW | infer img/s | x peer | infer peak MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    peer = {r["device"]: r for r in rows if r["model"] == PEER}
    for r in rows:
        p = peer.get(r["device"])
        tr = f"{r['train_images_per_s'] / p['train_images_per_s']:.2f}" if p else "-"
        ir = f"{r['infer_images_per_s'] / p['infer_images_per_s']:.2f}" if p else "-"
        lines.append(
            f"| {r['model']} | {r['device']} | {r['params_m']:.1f} | {r['train_crop']}² x "
            f"{r['train_batch']} | {r['train_images_per_s']:.2f} | {tr} | {r['train_peak_mib']:.0f} | "
            f"{r['infer_hw'][0]}x{r['infer_hw'][1]} | {r['infer_images_per_s']:.2f} | {ir} | "
            f"{r['infer_peak_mib']:.0f} |")
    lines += ["", "CPU peak memory is the growth of the process's peak RSS over its start "
              "(model, optimizer state and activations); GPU peak is torch's allocator peak.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--devices", nargs="+", default=None, help="default: cpu, plus cuda if available")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--train-crop", type=int, default=256)
    ap.add_argument("--train-batch", type=int, default=2)
    ap.add_argument("--infer-hw", type=int, nargs=2, default=(512, 512))
    ap.add_argument("--gpu-train-crop", type=int, default=512)
    ap.add_argument("--gpu-train-batch", type=int, default=8)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        res = run_one(args.one, args.device, args.train_crop, args.train_batch, tuple(args.infer_hw),
                      args.reps)
        print("RESULT " + json.dumps(res))
        return 0

    import segmentation_models_pytorch as smp
    import torch
    import transformers

    load_start = list(os.getloadavg())
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    rows = []
    for device in devices:
        crop = args.gpu_train_crop if device.startswith("cuda") else args.train_crop
        batch = args.gpu_train_batch if device.startswith("cuda") else args.train_batch
        for name in args.models:
            cmd = [sys.executable, __file__, "--one", name, "--device", device, "--reps",
                   str(args.reps), "--train-crop", str(crop), "--train-batch", str(batch),
                   "--infer-hw", *map(str, args.infer_hw)]
            t = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if proc.returncode != 0 or line is None:
                print(f"{name} on {device} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                continue
            rows.append(json.loads(line[len("RESULT "):]))
            r = rows[-1]
            print(f"{name:5s} {device}: train {r['train_images_per_s']:.2f} img/s "
                  f"({r['train_peak_mib']:.0f} MiB), infer {r['infer_images_per_s']:.2f} img/s "
                  f"({r['infer_peak_mib']:.0f} MiB)  [{time.perf_counter() - t:.0f} s]", flush=True)
    meta = {"platform": platform.platform(), "torch": torch.__version__,
            "transformers": transformers.__version__, "smp": smp.__version__,
            "threads": torch.get_num_threads(), "reps": args.reps,
            "load_average_start": load_start, "load_average_end": list(os.getloadavg()),
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "segmentation.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    (args.out / "segmentation.md").write_text(_markdown(rows, meta))
    print(f"wrote {args.out / 'segmentation.json'} and {args.out / 'segmentation.md'}")
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
