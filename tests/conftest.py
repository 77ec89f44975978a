"""Shared fixtures: a tiny synthetic flight generated once per test session.

``sample_flight`` is the flight folder (real-flight layout + ``ground_truth/``),
``sample_flight_data`` the validated :class:`scenes.flight.FlightData`. Both are
read-only by convention: a test that modifies files must copy the folder first
(``shutil.copytree(sample_flight, tmp_path / "f")``).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two xdist workers on two cores: one thread each beats two workers each
    # oversubscribing both cores with torch/OpenMP/OpenCV/numba threads (children inherit it).
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[_var] = "1"
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)

from scenes.flight import FlightData, read_flight
from synthetic import SyntheticConfig, generate_flight
from tests.tiny_qwen import tiny_qwen_dir  # noqa: F401  (session fixture: tiny offline Qwen2.5-VL)

#: The configuration behind ``sample_flight`` (24 frames of 480x270, 4 planning frames).
SAMPLE_CONFIG = SyntheticConfig.tiny(seed=7)


@pytest.fixture(scope="session")
def sample_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path to a tiny generated flight (see ``SAMPLE_CONFIG``); generated once per session."""
    return generate_flight(tmp_path_factory.mktemp("sample_flight") / "flight", SAMPLE_CONFIG)


@pytest.fixture(scope="session")
def sample_flight_data(sample_flight: Path) -> FlightData:
    """``read_flight(sample_flight)``."""
    return read_flight(sample_flight)
