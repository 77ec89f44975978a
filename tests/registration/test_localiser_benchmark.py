"""Every sequence of ``benchmarks/localiser.py`` through the localiser and its physics gate.

No ``ok`` frame may imply a ground speed above the UGV's limit. The speed is measured on
the simulator's true geometry (each ok position mapped onto the ground by the true camera),
not on the localiser's own estimate, less the localisation slack the gate states (twice its
``noise_m``: both ends of a move may be off by it). The localiser runs on the true
homographies: registration is not under test here, and the gate's promise must hold on
any registration. Slow (every benchmark sequence, about 3,000 frames of 1280x720).
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.localiser import (
    FPS,
    PHOTOS,
    REAL,
    SCENARIOS,
    VEHICLE_M,
    Scenario,
    as_arrays,
    physics_of,
)
from registration.ugv_tracker import UgvSeed, track_ugv
from scenes.coords import apply_homography
from scenes.images import read_rgb
from synthetic.ugv_sim import render_sequence
from tests._paths import REALDATA

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("sc", SCENARIOS, ids=[s.name for s in SCENARIOS])
def test_no_ok_frame_implies_a_speed_above_the_limit(sc: Scenario) -> None:
    photo = REALDATA / PHOTOS[sc.photo].relative_to(REAL)
    if not photo.is_file():
        pytest.skip(f"{photo} not present (set UDAV_REALDATA to the shared realdata folder)")
    seq = render_sequence(read_rgb(photo), sc.config(sc.seed))
    ids = seq.frame_ids
    physics, cfg = physics_of(sc, seq)
    x0, y0, x1, y1 = seq.boxes_px[0]
    obs = track_ugv(ids, seq.load, seq.true_H, UgvSeed.from_box(ids[0], x0, y0, x1, y1), cfg, physics=physics)
    gate = obs[ids[0]].meta["physics"]
    assert gate["max_speed_mps"] == sc.top_speed_mps() and gate["gsd_source"] == "the simulator's truth"
    xy, ok = as_arrays(seq, obs)
    idx = np.flatnonzero(ok)
    assert len(idx) >= 0.3 * len(ids), f"only {len(idx)} of {len(ids)} frames ok: the check would be vacuous"
    m_per_photo_px = VEHICLE_M / (seq.config.vehicle_px * seq.config.photo_px_per_px)
    ground = np.array([apply_homography(seq.H_photo_from_frame[i], xy[i][None])[0] for i in idx])
    dist_m = np.linalg.norm(np.diff(ground, axis=0), axis=1) * m_per_photo_px
    dt = np.diff(idx) / FPS
    net = (dist_m - 2 * gate["noise_m"]) / dt
    worst = int(np.argmax(net))
    assert net[worst] <= gate["max_speed_mps"] + 1e-6, (
        f"{sc.name}: ok frames {ids[idx[worst]]} -> {ids[idx[worst + 1]]} imply {net[worst]:.2f} m/s beyond the "
        f"slack ({dist_m[worst]:.2f} m in {dt[worst]:.1f} s), above {gate['max_speed_mps']} m/s")
