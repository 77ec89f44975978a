"""The sample-world simulator: deterministic off-road UAV flights with ground truth.

One simulator, in pieces: the static world (:mod:`synthetic.world`), the camera and its true
homographies (:mod:`synthetic.camera`), the moving agents and a UGV that drives itself
(:mod:`synthetic.agents`, :mod:`synthetic.drive`), annotators who draw PathGuides like
people (:mod:`synthetic.annotator`, :mod:`synthetic.guides`), and the localiser's renderer, a
UGV sprite over a real photo (:mod:`synthetic.ugv_sim`).

``generate_flight(out_dir, SyntheticConfig(seed=...))`` writes a flight in the real-flight
layout (docs/ARCHITECTURE.md, "A flight on disk"; read it back with
:func:`scenes.flight.read_flight`) plus ``ground_truth/`` (homographies, the UGV's true
track, true class masks); see :mod:`synthetic.generate` for the files and conventions.
"""

from synthetic.config import SyntheticConfig
from synthetic.generate import GT_DIR, generate_flight
from synthetic.truth import GroundTruth, read_ground_truth

__all__ = ["GT_DIR", "GroundTruth", "SyntheticConfig", "generate_flight", "read_ground_truth"]
