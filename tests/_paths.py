"""Where the shared real data lives: ``../shared/realdata`` beside the repository (CI lays it
there), else ``$UDAV_REALDATA``. Tests that need it skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("UDAV_REALDATA", REPO.parent / "shared" / "realdata"))
