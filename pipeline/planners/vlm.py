"""The VLM planner: Qwen2.5-VL (or a zero-shot sweep of families) deterministic / medoid / UDAV.

Planned only with a backend (``planners.vlm.backend``: ``transformers`` in-process or
``openai`` against vLLM servers); without one the report says how to add these rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from eval.labels import FamilyLabels
from pipeline.inputs import local_inputs
from pipeline.planners.registry import PlanJob, PlannerSpec, RemotePlanner, ReportNote, test_queries
from scenes.errors import ConfigError
from vlm.adapters import DEFAULT_ADAPTER, get_adapter
from vlm.udav import MODES, VlmMode

VLLM_LINE = get_adapter(DEFAULT_ADAPTER).serve_command()  # the README's line, from the same adapter
VLM_CONFIG_LINE = ("planners: {vlm: {backend: openai, config: {openai: {base_urls: "
                   "[http://127.0.0.1:8000/v1]}}}}")
DEFAULT_MODEL = "Qwen/Qwen2.5-VL-7B-Instruct"


@dataclass(frozen=True)
class VlmStage:
    """``planners.vlm``: VLM planner rows (Qwen2.5-VL). ``backend: none`` skips them; the report
    says how to add them.

    ``config`` is a ``udav plan vlm`` config mapping (see ``vlm/configs/vllm.yaml``):
    transformers / openai settings, sampler (pixel budget, convention, crop variant) and
    udav (k, k_ref, taus, seed). ``modes`` picks deterministic (greedy), medoid and udav.
    """

    backend: Literal["none", "transformers", "openai"] = "none"
    config: dict[str, Any] = field(default_factory=dict)
    modes: tuple[str, ...] = (VlmMode.DETERMINISTIC.value, VlmMode.UDAV.value)
    models: tuple[str, ...] = ()
    """Zero-shot sweep: model adapters or ``config.models`` entries, each planned in every mode
    (empty: the config's one model)."""
    tau: float | None = None
    """The threshold the report uses (default: the middle of the config's udav.taus). Finite and
    >= 0, no upper bound: u_i is relative to the start-target distance and may exceed 1."""

    def __post_init__(self) -> None:
        if self.tau is not None and not (math.isfinite(self.tau) and self.tau >= 0):
            raise ConfigError(f"tau must be a finite number >= 0 (u_i has no upper bound), got {self.tau!r}.",
                              key="tau", fix="set it to one of config.udav.taus, e.g. tau: 0.6, or remove it")
        for mode in self.modes:
            if mode not in MODES:
                raise ConfigError(f"unknown mode {mode!r}.", key="modes",
                                  fix=f"use {', '.join(MODES)}")


def vlm_modes(modes: tuple[str, ...]) -> list[str]:
    """The modes to run: ``udav`` writes the medoid records too, so ``medoid`` beside it is dropped."""
    return [m for m in modes if not (m == VlmMode.MEDOID and VlmMode.UDAV in modes)]


def _plan_config(v: VlmStage) -> Any:
    from scenes.config import from_dict
    from vlm.plan import PlanVlmConfig

    return from_dict(PlanVlmConfig, {**v.config, "backend": v.backend}, prefix="planners.vlm.config.")


def check(cfg: Any) -> None:
    from vlm.plan import sweep_configs

    v = cfg.planners.vlm
    vcfg = _plan_config(v)
    if v.models:
        try:
            sweep_configs(vcfg, list(v.models))
        except ConfigError as err:
            raise ConfigError(str(err), key="planners.vlm.models") from None
    if v.backend == "openai" and not vcfg.openai.base_urls:
        raise ConfigError("backend 'openai' needs base URLs.", key="planners.vlm.config.openai.base_urls",
                          fix="e.g. base_urls: ['http://127.0.0.1:8000/v1']")


def jobs(ctx: Any) -> list[PlanJob]:
    from vlm.plan import sweep_configs, vlm_planner

    v = ctx.settings
    vcfg = _plan_config(v)
    _, queries = test_queries(ctx)
    # one model, or every model of the zero-shot sweep in its own files (its own method names)
    runs = sweep_configs(vcfg, list(v.models)) if v.models else {None: vcfg}
    out = []
    for model, mcfg in runs.items():
        for mode in vlm_modes(tuple(v.modes)):
            stem = f"vlm_{model}_{mode}" if model else f"vlm_{mode}"
            def make(path: Path, _c: Any = mcfg, _m: str = mode) -> Any:
                return vlm_planner(_c, path, mode=_m, n_queries=len(queries))  # type: ignore[arg-type]

            def remote(path: Path, _c: Any = mcfg, _m: str = mode) -> RemotePlanner:
                return vlm_remote(_c, path, _m, len(queries))

            out.append(PlanJob(make, queries, stem, mode if model is None else f"{model}/{mode}", remote=remote))
    return out


def _build_on_actor(cfg: Any, mode: str, index: int, cache: Any) -> Any:
    """The UDAV runner of ``cfg`` on actor ``index`` (bound to one of the vLLM servers)."""
    import dataclasses

    from vlm.plan import build_sampler
    from vlm.runner import UdavPlanner

    if cfg.backend == "openai" and len(cfg.openai.base_urls) > 1:
        url = cfg.openai.base_urls[index % len(cfg.openai.base_urls)]
        cfg = dataclasses.replace(cfg, openai=dataclasses.replace(cfg.openai, base_urls=(url,)))
    return UdavPlanner(build_sampler(cfg, None, cache=cache), mode, cfg.udav)  # type: ignore[arg-type]


def _describe(cfg: Any, mode: str, n_queries: int, planner: Any) -> dict[str, Any]:
    from vlm.plan import vlm_manifest

    return vlm_manifest(cfg, planner.sampler, mode, n_queries)  # type: ignore[arg-type]


def vlm_remote(cfg: Any, path: Path, mode: str, n_queries: int) -> RemotePlanner:
    """How a Ray executor plans one VLM file: an actor per vLLM server (``openai``) or one model
    per actor on a GPU when the model is on CUDA (``transformers``); the response cache and the
    manifest stay the driver's."""
    from functools import partial

    from vlm.plan import cache_path_of, manifest_path_of, write_vlm_manifest

    if cfg.backend == "openai":
        actors, gpus = len(cfg.openai.base_urls), 0.0
    else:
        actors, gpus = 1, 0.0 if cfg.transformers.device == "cpu" else 1.0
    return RemotePlanner(build=partial(_build_on_actor, cfg, mode), actors=actors, gpus=gpus,
                         cache=cache_path_of(cfg, path), describe=partial(_describe, cfg, mode, n_queries),
                         record=partial(write_vlm_manifest, manifest_path_of(path)))


def external(cfg: Any) -> list[Any]:
    v = cfg.planners.vlm
    sect = v.config.get(v.backend) or {}
    return local_inputs(sect.get("model"), sect.get("adapter"))


def model_ids(v: VlmStage) -> dict[str, str]:
    sect = v.config.get(v.backend, {})
    ids = {"vlm": str(sect.get("model") or sect.get("model_path") or DEFAULT_MODEL)}
    if v.models:
        ids["vlm_sweep"] = ",".join(v.models)
    return ids


def tau(v: VlmStage, taus: list[float]) -> float | None:
    if v.tau is not None and round(v.tau, 2) in taus:
        return float(round(v.tau, 2))
    return None


def note(v: VlmStage) -> ReportNote | None:
    if v.backend != "none":
        return None
    return ReportNote("Qwen2.5-VL rows", (
        "The Qwen / UDAV rows need a VLM backend, and this run has none (planners.vlm.backend: none). "
        "Serve the model on a GPU and add one line to the run config, then rerun: only the VLM, "
        "score and report stages run again.",), f"{VLLM_LINE}\n# in the run config:\n{VLM_CONFIG_LINE}")


def audit(path: Path) -> list[str]:
    """The answer-frame check of a finished predictions file (warnings for the run log)."""
    from vlm.plan import frame_warnings

    return frame_warnings(path)


SPEC = PlannerSpec(
    name="vlm", settings=VlmStage, jobs=jobs, check=check, external=external,
    enabled=lambda v: v.backend != "none", description=lambda v: f"Qwen2.5-VL via {v.backend}",
    families={"qwen": FamilyLabels("Qwen", udav="UDAV", stem="vlm")}, swept=True, tau=tau,
    model_ids=model_ids, note=note, audit=audit)
