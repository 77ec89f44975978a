"""Frame registration and executed-track recovery (stage "register", docs/ARCHITECTURE.md).

Convention: ``H_ref_from_cur`` (3x3 float64) maps current-frame pixels (x right, y down)
into the reference frame; see :mod:`registration.geometry`.

* :func:`register_pair` -- one pair, with quality and an ok / weak / failed status;
* :func:`register_sequence` -- consecutive pairs, bridges, keyframes, chains, gaps, drift;
* :mod:`registration.motion` -- affine or homography per pair, from the photos' attitude;
* :mod:`registration.localise` -- UGV positions from LabelMe, CSV, template tracking, GPS;
* :func:`track_ugv` -- the UGV localiser that is right or says it is lost (``--ugv track``);
* :func:`executed_track` -- the UGV's later positions carried back into a planning frame;
* :mod:`registration.stage` -- the `udav register` / `udav tracks` library functions.
"""

from registration.chain import Link, SequenceRegistration, register_sequence
from registration.config import QualityThresholds, RegistrationConfig, SequenceConfig
from registration.geometry import (
    compose,
    corner_error_px,
    cycle_error_overlap_px,
    cycle_error_px,
    invert,
)
from registration.localise import TrackerConfig, UgvObservation, UgvStatus
from registration.motion import Attitude, pair_model, read_attitude
from registration.pairwise import RegistrationResult, register_pair
from registration.quality import PairStatus
from registration.store import read_registration, write_registration
from registration.tracks import ExecutedTrack, TrackConfig, executed_references, executed_track
from registration.ugv_tracker import UgvSeed, UgvTrackerConfig, track_ugv

__all__ = [
    "Attitude",
    "ExecutedTrack",
    "Link",
    "PairStatus",
    "QualityThresholds",
    "RegistrationConfig",
    "RegistrationResult",
    "SequenceConfig",
    "SequenceRegistration",
    "TrackConfig",
    "TrackerConfig",
    "UgvObservation",
    "UgvSeed",
    "UgvStatus",
    "UgvTrackerConfig",
    "compose",
    "corner_error_px",
    "cycle_error_overlap_px",
    "cycle_error_px",
    "executed_references",
    "executed_track",
    "invert",
    "pair_model",
    "read_attitude",
    "read_registration",
    "register_pair",
    "register_sequence",
    "track_ugv",
    "write_registration",
]
