"""Where the shared real data lives: ``$UDAV_REALDATA``, else ``../shared/realdata`` beside the
repository (CI lays it there), else the workplace's ``/work/shared/realdata``. Tests that
need it skip when none exists."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_CANDIDATES = [REPO.parent / "shared" / "realdata", Path("/work/shared/realdata")]
REALDATA = Path(os.environ["UDAV_REALDATA"]) if "UDAV_REALDATA" in os.environ else next(
    (p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[0])
