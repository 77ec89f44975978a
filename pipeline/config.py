"""The run configuration (YAML) of `udav run` and `udav demo`.

Validated on load: unknown keys get a did-you-mean, missing flight folders and
impossible combinations get one line naming the key and the fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from pipeline.executor import ExecutorConfig
from pipeline.planners.registry import check_run_config, planners_from_mapping, planners_type
from scenes.config import from_dict, load_mapping
from scenes.errors import ConfigError
from scenes.names import check_name


@dataclass(frozen=True)
class SyntheticFlight:
    """Generate the embedded synthetic sample flight instead of reading a folder.

    ``tiny`` starts from the 24-frame test flight; ``options`` are `synthetic.
    SyntheticConfig` keys (n_frames, width, height, gsd_m, annotate_every, ...)."""

    seed: int = 0
    tiny: bool = False
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FlightEntry:
    """One flight: a folder in the real-flight layout, or `synthetic: {...}`."""

    path: Path | None = None
    name: str | None = None
    synthetic: SyntheticFlight | None = None
    n_test_frames: int | None = None
    test_fraction: float | None = 0.3


@dataclass(frozen=True)
class SplitConfig:
    """The paper's block split of the annotated frames (its seed is ``seeds.split``)."""

    block_size: int = 10
    val_fraction: float = 0.0
    seed: int | None = None
    """Not used: kept only to point old configs at ``seeds.split``."""

    def __post_init__(self) -> None:
        if self.seed is not None:
            raise ConfigError(f"split.seed ({self.seed}) is not read; the split's seed is seeds.split.",
                              key="split.seed", fix=f"remove it and set seeds: {{split: {self.seed}}}")
        # the same ranges as scenes.split.block_split, refused at load instead of in the split stage
        if not _is_int(self.block_size) or self.block_size < 1:
            raise ConfigError(f"block_size must be an integer >= 1 (frames per block), got "
                              f"{self.block_size!r}.", key="block_size",
                              fix="set e.g. block_size: 10 (the paper's blocks)")
        if not (math.isfinite(self.val_fraction) and 0.0 <= self.val_fraction < 1.0):
            raise ConfigError(f"val_fraction must lie in [0, 1) (of the annotated frames), got "
                              f"{self.val_fraction!r}.", key="val_fraction",
                              fix="set e.g. val_fraction: 0.1, or 0.0 for no validation frames")


@dataclass(frozen=True)
class SegmentationStage:
    """`config` is a segmentation config mapping (see `udav segment train --help`)."""

    enabled: bool = True
    config: dict[str, Any] = field(default_factory=dict)
    source: Literal["predicted", "labels"] = "predicted"


@dataclass(frozen=True)
class TracksStage:
    """``tracks``: where the executed tracks' UGV positions come from.

    ``ugv``: ``csv`` (the flight's ``ugv.csv``), ``labelme`` (LabelMe ``ugv`` shapes), ``track``
    (the localiser, :func:`registration.ugv_tracker.track_ugv`, from the first annotated frame),
    or ``auto``: ``ugv.csv`` when present, else LabelMe, and the localiser when that source
    holds the UGV in only one frame (a real flight annotated once). ``localiser``: a
    :class:`registration.ugv_tracker.UgvTrackerConfig` mapping. ``min_ok_share`` and
    ``max_gap_frames``: a track whose UGV is verified in fewer of its frames, or missing for
    longer, is ``unreliable`` and left out (:class:`registration.tracks.TrackConfig`).
    """

    ugv: Literal["auto", "csv", "labelme", "track"] = "auto"
    localiser: dict[str, Any] = field(default_factory=dict)
    min_ok_share: float = 0.5
    max_gap_frames: int = 0

    def __post_init__(self) -> None:
        from registration.tracks import TrackConfig
        from registration.ugv_tracker import UgvTrackerConfig

        from_dict(UgvTrackerConfig, dict(self.localiser), prefix="tracks.localiser.")
        try:
            TrackConfig(min_ok_share=self.min_ok_share, max_gap_frames=self.max_gap_frames)
        except ConfigError as err:
            raise ConfigError(err.message, key=f"tracks.{err.key}", fix=err.fix) from None


MAX_SEED = 2**32 - 1  # numpy's and torch's seeds


@dataclass(frozen=True)
class Seeds:
    split: int = 0
    segmentation: int = 0
    sampling: int = 0
    bootstrap: int = 0

    def __post_init__(self) -> None:
        for name in ("split", "segmentation", "sampling", "bootstrap"):
            value = getattr(self, name)
            if not 0 <= value <= MAX_SEED:
                raise ConfigError(f"seed {value} is out of range: allowed 0..{MAX_SEED}.", key=name,
                                  fix="give a non-negative integer seed")


@dataclass(frozen=True)
class RunConfig:
    """Everything `udav run` needs. Relative paths resolve against the config file's folder."""

    flights: tuple[FlightEntry, ...]
    name: str = "run"
    out_dir: Path = Path("runs/run")
    split: SplitConfig = field(default_factory=SplitConfig)
    classes: Path | None = None
    costs: dict[str, Any] = field(default_factory=dict)
    registration: dict[str, Any] = field(default_factory=dict)
    tracks: TracksStage = field(default_factory=TracksStage)
    closed_loop: Any = field(default_factory=lambda: _closed_loop_stage({}))
    """``closed_loop``: :class:`pipeline.closed_loop.ClosedLoopStage`."""
    segmentation: SegmentationStage = field(default_factory=SegmentationStage)
    planners: Any = field(default_factory=lambda: planners_from_mapping({}))
    """One section per registered planner (:func:`pipeline.planners.registry.planners_type`)."""
    m: int = 16
    robot_radius_m: float | None = 0.3
    seeds: Seeds = field(default_factory=Seeds)
    report_queries: int = 3
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    """``executor``: where the per-flight stages run (:mod:`pipeline.executor`); never hashed."""

    def __post_init__(self) -> None:
        if not type(self.closed_loop).__name__ == "ClosedLoopStage":
            object.__setattr__(self, "closed_loop", _closed_loop_stage(self.closed_loop))
        if not isinstance(self.planners, planners_type()):
            object.__setattr__(self, "planners", planners_from_mapping(self.planners))
        if not self.flights:
            raise ConfigError("at least one flight is needed.", key="flights",
                              fix="add '- path: FLIGHT_DIR' or '- synthetic: {}'")
        if self.m < 2:
            raise ConfigError(f"m must be >= 2, got {self.m}.", key="m")
        r = self.robot_radius_m
        if r is not None and not (math.isfinite(r) and r >= 0):
            raise ConfigError(f"robot_radius_m must be a finite number >= 0 (metres), got {r!r}.",
                              key="robot_radius_m",
                              fix="set the UGV's radius, e.g. robot_radius_m: 0.3, or null for a point robot")
        if self.report_queries < 0:
            raise ConfigError(f"report_queries must be an integer >= 0 (queries drawn in the report), "
                              f"got {self.report_queries!r}.", key="report_queries",
                              fix="set e.g. report_queries: 3, or 0 for none")


def _closed_loop_stage(value: Any) -> Any:
    """``closed_loop`` (a mapping, or true/false for ``enabled``) -> its dataclass."""
    from pipeline.closed_loop import ClosedLoopStage

    if isinstance(value, bool):
        value = {"enabled": value}
    if not isinstance(value, dict):
        raise ConfigError(f"{value!r} is not a mapping.", key="closed_loop",
                          fix="closed_loop: {modes: [open, replan]} or closed_loop: false")
    return from_dict(ClosedLoopStage, value, prefix="closed_loop.")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _resolve(cfg: RunConfig, base: Path, path: Path | None) -> RunConfig:
    flights = []
    names: set[str] = set()
    for i, fl in enumerate(cfg.flights):
        key = f"flights[{i}]"
        if (fl.path is None) == (fl.synthetic is None):
            raise ConfigError("give exactly one of 'path' or 'synthetic'.", key=key, path=path)
        if fl.path is not None:
            p = fl.path if fl.path.is_absolute() else (base / fl.path)
            if not p.is_dir():
                raise ConfigError(f"flight folder {p} does not exist.", key=f"{key}.path", path=path,
                                  fix="point it at a folder in the real-flight layout (see README)")
            fl = replace(fl, path=p)
        if fl.n_test_frames is not None:
            _check_n_test_frames(fl, f"{key}.n_test_frames", path)
        if fl.path is not None:
            _check_real_flight(fl, key, path)
        if fl.test_fraction is not None and not 0.0 < fl.test_fraction < 1.0 and fl.n_test_frames is None:
            raise ConfigError(f"test_fraction {fl.test_fraction} is not in (0, 1).",
                              key=f"{key}.test_fraction", path=path)
        if fl.name is not None:
            nm = check_name(fl.name, "flight name", key=f"{key}.name", path=path)
        elif fl.path is not None:  # the flight's own name (flight.json), else its folder's
            nm = _flight_json_name(fl.path, f"{key}.name")
        else:
            nm = f"S{i + 1}"
        if nm in names:
            raise ConfigError(f"two flights are named {nm!r}.", key=f"{key}.name", path=path,
                              fix="give each flight a distinct 'name'")
        names.add(nm)
        flights.append(replace(fl, name=nm))
    out = cfg.out_dir if cfg.out_dir.is_absolute() else Path.cwd() / cfg.out_dir
    classes = cfg.classes
    if classes is not None and not classes.is_absolute():
        classes = base / classes
    if classes is not None and not classes.is_file():
        raise ConfigError(f"classes file {classes} does not exist.", key="classes", path=path,
                          fix="point it at a classes YAML (see segmentation/configs), or remove the key "
                              "to use the segmentation config's classes")
    resolved = replace(cfg, flights=tuple(flights), out_dir=out, classes=classes)
    validate_sections(resolved, path)
    check_run_config(resolved, path)
    return resolved


def _check_n_test_frames(fl: FlightEntry, key: str, path: Path | None) -> None:
    """``n_test_frames`` is a whole number of frames (at most the flight's annotated frames:
    :func:`_check_real_flight`; a synthetic flight's split checks that bound when it runs)."""
    n = fl.n_test_frames
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise ConfigError(f"n_test_frames must be an integer >= 0 (test frames of this flight), got {n!r}.",
                          key=key, path=path, fix="set e.g. n_test_frames: 30, or use test_fraction: 0.3")


def _check_real_flight(fl: FlightEntry, key: str, path: Path | None) -> None:
    """What the split needs of a real flight (two annotated frames, n_test_frames at most their
    number), read now: frames.csv and pathguides.json only (:func:`ingest.validate.check_split_inputs`)."""
    from ingest.validate import check_split_inputs

    assert fl.path is not None
    check_split_inputs(fl.path, fl.n_test_frames, key=f"{key}.n_test_frames", path=path)


def validate_sections(cfg: RunConfig, path: Path | None) -> None:
    """Build every nested config now (segmentation model and trainer, cost table, registration;
    each planner checks its own section in :func:`check_run_config`), so a typo or a bad value is one line naming its full
    key and the file before any stage runs, not an error after minutes of registration."""
    from baselines.segmentation.config import config_from_mapping
    from costmaps.config import CostConfig
    from registration.config import SequenceConfig

    if cfg.segmentation.enabled:
        config_from_mapping(dict(cfg.segmentation.config), path=path, prefix="segmentation.config.")
    from_dict(CostConfig, dict(cfg.costs), path=path, prefix="costs.")
    from_dict(SequenceConfig, dict(cfg.registration), path=path, prefix="registration.")


def _flight_json_name(root: Path, key: str) -> str:
    """The name a flight folder gives itself: ``flight.json``'s ``name``, else the folder's name.

    It becomes a folder of the run (``data/<name>``, ``register/<name>``, ...), so it is checked
    now (:func:`scenes.names.check_name`): ``--dry-run`` refuses a name that is a path too."""
    import json

    try:
        meta = json.loads((root / "flight.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        meta = None  # the data stage reports a broken flight.json with its own message
    name = meta.get("name") if isinstance(meta, dict) else None
    if name is None or name == "":
        return check_name(root.name, "flight folder name", path=root,
                          fix=f"set 'name' in {root / 'flight.json'} or '{key}' in the run config")
    return check_name(name, "flight name", path=root / "flight.json",
                      fix="set 'name' in flight.json to a plain name such as 'D1' (letters, digits, '-', "
                      "'_' and '.', not first); it names the flight's folders in the run")


def load_run_config(path: str | Path, *, out_dir: str | Path | None = None) -> RunConfig:
    path = Path(path)
    data = load_mapping(path)
    if out_dir is not None:
        data["out_dir"] = str(out_dir)
    cfg = from_dict(RunConfig, data, path=path)
    return _resolve(cfg, path.resolve().parent, path)


def run_config_from_mapping(data: dict[str, Any], base: Path | None = None) -> RunConfig:
    cfg = from_dict(RunConfig, data)
    return _resolve(cfg, base or Path.cwd(), None)
