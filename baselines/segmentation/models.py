"""Segmentation networks behind one small interface.

:class:`SegmentationModel` is what the trainer, the evaluator and inference see:
``forward(images)`` takes (B, 3, H, W) float32 RGB in [0, 1] and returns (B, C, H, W)
float logits at the input resolution. Normalisation (ImageNet mean/std), padding to the
network's stride and upsampling live inside, so every family is used the same way.

Families:
- ``segformer``: transformers ``SegformerForSemanticSegmentation`` b0..b5 built from
  ``SegformerConfig`` with the published sizes (Xie et al. 2021, Table 6), weights from a
  local folder or Hub id when available, loaded offline-safe.
- ``smp``: segmentation_models_pytorch (``smp.create_model``), ``encoder_weights=None``.
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from baselines.segmentation.config import ModelConfig
from scenes.errors import BackendError, ConfigError

log = logging.getLogger(__name__)

#: Published MiT encoder sizes (SegFormer paper Table 6 / the nvidia/mit-b* configs).
SEGFORMER_VARIANTS: dict[str, dict[str, Any]] = {
    "b0": {"hidden_sizes": (32, 64, 160, 256), "depths": (2, 2, 2, 2), "decoder_hidden_size": 256},
    "b1": {"hidden_sizes": (64, 128, 320, 512), "depths": (2, 2, 2, 2), "decoder_hidden_size": 256},
    "b2": {"hidden_sizes": (64, 128, 320, 512), "depths": (3, 4, 6, 3), "decoder_hidden_size": 768},
    "b3": {"hidden_sizes": (64, 128, 320, 512), "depths": (3, 4, 18, 3), "decoder_hidden_size": 768},
    "b4": {"hidden_sizes": (64, 128, 320, 512), "depths": (3, 8, 27, 3), "decoder_hidden_size": 768},
    "b5": {"hidden_sizes": (64, 128, 320, 512), "depths": (3, 6, 40, 3), "decoder_hidden_size": 768},
}
_HEADS = (1, 2, 5, 8)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class WeightsReport:
    """How the weights were obtained; recorded in the run manifest.

    ``status`` is ``pretrained`` (loaded from ``source``), ``random`` (random init, with
    ``warning`` saying why) or ``checkpoint`` (restored from a training checkpoint).
    """

    status: str
    source: str | None = None
    warning: str | None = None
    missing_keys: int = 0
    mismatched_keys: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class SegmentationModel(nn.Module):
    """Base wrapper: normalise, pad to ``pad_multiple``, run ``_logits``, crop/upsample back.

    Subclasses implement ``_logits(x)`` on normalised, padded (B, 3, H', W') input and may
    return logits at any resolution (SegFormer's are at 1/4).
    """

    pad_multiple: int = 32

    def __init__(self, num_classes: int, spec: ModelConfig) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.spec = spec
        self.weights_report = WeightsReport(status="random", warning="not loaded")
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def _logits(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) float RGB in [0, 1] -> (B, C, H, W) logits."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images of shape (B, 3, H, W), got {tuple(images.shape)}")
        h, w = images.shape[-2:]
        mean, std = self.get_buffer("mean"), self.get_buffer("std")
        x = (images - mean) / std
        m = self.pad_multiple
        ph, pw = (-h) % m, (-w) % m
        if ph or pw:
            mode = "reflect" if (ph < h and pw < w) else "replicate"
            x = F.pad(x, (0, pw, 0, ph), mode=mode)
        logits = self._logits(x)
        hp, wp = h + ph, w + pw
        if logits.shape[-2:] != (hp, wp):
            logits = F.interpolate(logits, size=(hp, wp), mode="bilinear", align_corners=False)
        return logits[..., :h, :w]

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def segformer_config(spec: ModelConfig, num_classes: int, class_names: tuple[str, ...] | None = None,
                     ignore_index: int = 255) -> Any:
    """A ``SegformerConfig`` for ``spec.variant`` with any size overrides applied."""
    from transformers import SegformerConfig

    if spec.variant not in SEGFORMER_VARIANTS:
        raise ConfigError(f"unknown SegFormer variant {spec.variant!r}.", key="model.variant",
                          fix=f"use one of {sorted(SEGFORMER_VARIANTS)}")
    sizes = dict(SEGFORMER_VARIANTS[spec.variant])
    hidden = tuple(spec.hidden_sizes or sizes["hidden_sizes"])
    depths = tuple(spec.depths or sizes["depths"])
    heads = tuple(spec.num_attention_heads or _HEADS)
    if not (len(hidden) == len(depths) == len(heads) == 4):
        raise ConfigError("hidden_sizes, depths and num_attention_heads need 4 entries each.",
                          key="model.hidden_sizes")
    bad = [(h, n) for h, n in zip(hidden, heads, strict=True) if h % n]
    if bad:
        raise ConfigError(f"hidden size {bad[0][0]} is not divisible by {bad[0][1]} heads.",
                          key="model.num_attention_heads")
    names = class_names or tuple(f"class_{i}" for i in range(num_classes))
    return SegformerConfig(  # type: ignore[call-arg]
        hidden_sizes=list(hidden), depths=list(depths), num_attention_heads=list(heads),
        decoder_hidden_size=spec.decoder_hidden_size or sizes["decoder_hidden_size"],
        drop_path_rate=spec.drop_path_rate, classifier_dropout_prob=spec.classifier_dropout_prob,
        num_labels=num_classes, id2label=dict(enumerate(names)),
        label2id={n: i for i, n in enumerate(names)}, semantic_loss_ignore_index=ignore_index,
    )


def _offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "0").lower() in ("1", "true", "yes", "on")


class SegformerSegmenter(SegmentationModel):
    """transformers SegFormer; logits come out at 1/4 resolution and are upsampled."""

    def __init__(self, spec: ModelConfig, num_classes: int, class_names: tuple[str, ...] | None = None,
                 load_weights: bool = True) -> None:
        super().__init__(num_classes, spec)
        from transformers import SegformerForSemanticSegmentation

        cfg = segformer_config(spec, num_classes, class_names)
        self.net: nn.Module | None = None
        if spec.pretrained and load_weights:
            local_only = _offline() or not spec.allow_download
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    # our config fixes the architecture (the variant), the checkpoint only
                    # supplies weights; the class head is re-initialised for our classes
                    loaded: Any = SegformerForSemanticSegmentation.from_pretrained(
                        spec.pretrained, config=cfg, ignore_mismatched_sizes=True,
                        local_files_only=local_only, output_loading_info=True,
                    )
                net, info = loaded
                mismatched = [k[0] if isinstance(k, (tuple, list)) else str(k)
                              for k in info.get("mismatched_keys", [])]
                wrong = [k for k in mismatched if "classifier" not in k]
                if wrong:
                    raise ConfigError(
                        f"weights {spec.pretrained!r} do not fit SegFormer-{spec.variant} "
                        f"({len(wrong)} tensors differ in shape, e.g. {wrong[0]}).",
                        key="model.variant",
                        fix="set model.variant (and size overrides) to the checkpoint's variant")
                self.net = net
                self.weights_report = WeightsReport(
                    status="pretrained", source=spec.pretrained,
                    missing_keys=len(info.get("missing_keys", [])),
                    mismatched_keys=len(mismatched))
            except ConfigError:
                raise
            except (OSError, ValueError) as err:
                msg = (f"could not load SegFormer weights {spec.pretrained!r} "
                       f"({'offline' if local_only else 'online'}): {str(err).splitlines()[0]}; "
                       "using RANDOM initialisation")
                if spec.require_weights:
                    raise BackendError(msg + ". Fix: put the weights in a local folder and set "
                                       "model.pretrained to it, or set model.allow_download.") from None
                log.warning(msg)
                self.weights_report = WeightsReport(status="random", source=spec.pretrained, warning=msg)
        if self.net is None:
            self.net = SegformerForSemanticSegmentation(cfg)
            if not spec.pretrained:
                self.weights_report = WeightsReport(
                    status="random", warning="no pretrained weights configured (model.pretrained "
                    "is null): RANDOM initialisation")
                if load_weights:
                    log.warning("SegFormer %s: random initialisation (no model.pretrained)", spec.variant)
        self.hf_config = self.net.config

    def _logits(self, x: torch.Tensor) -> torch.Tensor:
        assert self.net is not None
        return self.net(pixel_values=x).logits


class SmpSegmenter(SegmentationModel):
    """segmentation_models_pytorch model (``smp.create_model``), never downloading weights."""

    def __init__(self, spec: ModelConfig, num_classes: int) -> None:
        super().__init__(num_classes, spec)
        import segmentation_models_pytorch as smp

        try:
            self.net = smp.create_model(spec.arch, encoder_name=spec.encoder_name,
                                        encoder_weights=None, in_channels=3, classes=num_classes,
                                        **spec.smp_kwargs)
        except (KeyError, ValueError, TypeError) as err:
            raise ConfigError(f"smp cannot build arch {spec.arch!r} with encoder "
                              f"{spec.encoder_name!r}: {err}.", key="model.arch",
                              fix="see segmentation_models_pytorch's list of architectures/encoders"
                              ) from None
        self.weights_report = WeightsReport(
            status="random", warning="smp encoder_weights=None (offline): RANDOM initialisation")

    def _logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def build_model(spec: ModelConfig, num_classes: int, class_names: tuple[str, ...] | None = None,
                *, load_weights: bool = True, seed: int | None = None) -> SegmentationModel:
    """Build the network described by ``spec`` with ``num_classes`` outputs.

    ``seed`` seeds the random initialisation (torch's global generator is forked, so the
    caller's RNG state is untouched). ``load_weights=False`` skips ``spec.pretrained``
    (used when a checkpoint is restored right after).
    """
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
        if spec.family == "segformer":
            return SegformerSegmenter(spec, num_classes, class_names, load_weights=load_weights)
        if spec.family == "smp":
            return SmpSegmenter(spec, num_classes)
    raise ConfigError(f"unknown model family {spec.family!r}.", key="model.family",
                      fix="use 'segformer' or 'smp'")
