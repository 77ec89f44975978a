"""`SyntheticConfig`: every size, speed and effect of the synthetic sample flight.

Physical sizes are in metres and converted to world pixels with ``gsd_m``, so a
smaller frame with a coarser ``gsd_m`` shows the same scene at lower resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from scenes.errors import ConfigError
from synthetic.annotator import DEFAULT_STYLES, OPERATOR_STYLE, AnnotatorStyle
from synthetic.drive import RobotConfig


@dataclass(frozen=True)
class SyntheticConfig:
    """Parameters of :func:`synthetic.generate_flight` (deterministic by ``seed``)."""

    seed: int = 0
    n_frames: int = 80
    width: int = 960
    height: int = 540
    fps: float = 2.0
    """Frame rate of the written (full-rate) sequence, frames per second."""
    gsd_m: float = 0.04
    """Ground sampling distance of the world mosaic, metres per world pixel (= nominal frame gsd)."""
    altitude_m: float = 40.0
    ugv_speed_mps: float = 1.2
    camera_lead: float = 0.22
    """How far ahead of the UGV (fraction of the frame width) the camera centre flies."""
    yaw_jitter_deg: float = 6.0
    """Amplitude of the camera's yaw wobble about the (damped) trail direction."""
    scale_jitter: float = 0.04
    """Relative amplitude of altitude (scale) changes."""
    perspective: float = 0.012
    """Corner jitter of the frame footprint, fraction of the frame size (perspective change)."""
    lighting: float = 0.10
    """Amplitude of global gain changes and moving cloud shadows."""
    noise_sigma: float = 2.0
    """Gaussian sensor noise, grey levels (0-255)."""
    blur_sigma: tuple[float, float] = (0.3, 0.8)
    """Range of the per-frame Gaussian blur sigma, pixels."""
    trail_width_m: float = 2.2
    trail_meander_m: float = 5.5
    """Amplitude of the trail's largest bend (its two smaller harmonics are 1/2 and 1/4 of it)."""
    trail_wavelength_m: tuple[float, float] = (22.0, 50.0)
    """Range of the wavelengths of the trail's three bends."""
    lookahead_s: float = 10.0
    """The operator's horizon: PathGuide 1 aims at the trail point this many seconds of
    cruising ahead of the UGV (pulled back into the image when it would leave it)."""
    annotate_every: int = 4
    """Every n-th frame gets PathGuides and LabelMe labels (a real dataset's planning frames)."""
    label_all_frames: bool = False
    """Also write LabelMe files for the frames without PathGuides."""
    n_alternatives: int = 4
    """PathGuides 2..(1 + n) per planning frame: alternative targets through free terrain."""
    guide_clearance_m: float = 0.5
    """Minimum distance a drawn alternative PathGuide keeps from any obstacle pixel."""
    density: float = 1.0
    """Multiplier on the number of trees, rocks, benches, people and animals."""
    terrain: str = "meadow"
    """The terrain kind (a name; :data:`synthetic.terrains.TERRAINS` holds the presets)."""
    pond_factor: float = 1.0
    """Multiplier on the number of ponds (1-2 by default); the next four likewise."""
    barrier_factor: float = 1.0
    rock_factor: float = 1.0
    bench_factor: float = 1.0
    tree_factor: float = 1.0
    stream_chance: float = 0.7
    """Probability of a stream beside the trail."""
    trail_obstacles_per_100m: float = 14.0
    """Rocks lying on the trail or at its edge, per 100 m of trail (times ``density``)."""
    crossers: int = 2
    """People or animals whose pacing crosses the trail (the UGV must react to them)."""
    annotators: tuple[AnnotatorStyle, ...] = DEFAULT_STYLES
    """The labelling team: the five PathGuides of a planning frame are drawn by one of them
    (chosen by weight), from that frame alone."""
    operator: AnnotatorStyle = OPERATOR_STYLE
    """The person commanding the UGV: every ``operator_every_s`` they draw, on the frame of that
    moment, the route it is to drive next, independently of the labelling team."""
    operator_every_s: float = 5.0
    """The operator sends the UGV a new route this often (and whenever it has arrived)."""
    robot: RobotConfig = field(default_factory=RobotConfig)
    """The UGV's controller and dynamics (it follows the latest PathGuide 1)."""
    image_format: Literal["jpg", "png"] = "jpg"
    jpeg_quality: int = 92
    name: str = ""
    """Flight name; empty = ``synthetic-s<seed>``."""

    def __post_init__(self) -> None:
        checks = [
            ("n_frames", self.n_frames >= 2, "at least 2"),
            ("width", self.width >= 64, ">= 64"),
            ("height", self.height >= 64, ">= 64"),
            ("fps", self.fps > 0, "> 0"),
            ("gsd_m", self.gsd_m > 0, "> 0"),
            ("ugv_speed_mps", self.ugv_speed_mps > 0, "> 0"),
            ("annotate_every", self.annotate_every >= 1, ">= 1"),
            ("lookahead_s", self.lookahead_s > 0, "> 0"),
            ("n_alternatives", 0 <= self.n_alternatives <= 4, "0..4"),
            ("camera_lead", 0 <= self.camera_lead < 0.45, "in [0, 0.45)"),
            ("jpeg_quality", 1 <= self.jpeg_quality <= 100, "1..100"),
            ("density", self.density >= 0, ">= 0"),
            ("crossers", self.crossers >= 0, ">= 0"),
            ("operator_every_s", self.operator_every_s > 0, "> 0"),
            ("trail_obstacles_per_100m", self.trail_obstacles_per_100m >= 0, ">= 0"),
            ("pond_factor", self.pond_factor >= 0, ">= 0"),
            ("barrier_factor", self.barrier_factor >= 0, ">= 0"),
            ("rock_factor", self.rock_factor >= 0, ">= 0"),
            ("bench_factor", self.bench_factor >= 0, ">= 0"),
            ("tree_factor", self.tree_factor >= 0, ">= 0"),
            ("stream_chance", 0 <= self.stream_chance <= 1, "in [0, 1]"),
            ("trail_meander_m", self.trail_meander_m >= 0, ">= 0"),
            ("trail_wavelength_m", 0 < self.trail_wavelength_m[0] <= self.trail_wavelength_m[1],
             "(low, high) with 0 < low <= high"),
            ("annotators", len(self.annotators) >= 1 and sum(a.weight for a in self.annotators) > 0,
             "at least one style with a weight > 0"),
        ]
        for key, ok, expected in checks:
            if not ok:
                raise ConfigError(f"{getattr(self, key)!r} must be {expected}.", key=key)
        if self.image_format not in ("jpg", "png"):
            raise ConfigError(f"{self.image_format!r} is not 'jpg' or 'png'.", key="image_format")
        lo, hi = self.blur_sigma
        if not 0 <= lo <= hi:
            raise ConfigError(f"{self.blur_sigma!r} must be (low, high) with 0 <= low <= high.",
                              key="blur_sigma")

    @property
    def flight_name(self) -> str:
        return self.name or f"synthetic-s{self.seed}"

    def px(self, metres: float) -> float:
        """Metres on the ground -> world pixels."""
        return metres / self.gsd_m

    @classmethod
    def tiny(cls, seed: int = 0, **overrides: object) -> SyntheticConfig:
        """A small flight for tests: 24 frames of 480x270 at twice the default gsd."""
        base = cls(seed=seed, n_frames=24, width=480, height=270, gsd_m=0.08, lookahead_s=4.0)
        return replace(base, **overrides)  # type: ignore[arg-type]
