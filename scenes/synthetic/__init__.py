"""The synthetic sample flight: a small, deterministic off-road UAV flight with ground truth.

``generate_flight(out_dir, SyntheticConfig(seed=...))`` writes a flight in the
real-flight layout of DESIGN.md (read it back with :func:`scenes.flight.read_flight`)
plus ``ground_truth/`` (homographies, the UGV's true track, true class masks);
see :mod:`scenes.synthetic.generate` for the files and conventions.
"""

from scenes.synthetic.config import SyntheticConfig
from scenes.synthetic.generate import GT_DIR, generate_flight
from scenes.synthetic.truth import GroundTruth, read_ground_truth

__all__ = ["GT_DIR", "GroundTruth", "SyntheticConfig", "generate_flight", "read_ground_truth"]
