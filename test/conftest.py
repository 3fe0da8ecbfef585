"""Shared fixtures: a calibration cache per test session, the default configuration."""

from __future__ import annotations

import pytest

from soul_ao.config import load_config
from soul_ao.physics.calibration import CalibrationCache
from soul_ao.threads import limit_blas_threads

limit_blas_threads()      # as the loop processes run: one BLAS thread (bit-identical comparisons)


@pytest.fixture(scope="session")
def cache(tmp_path_factory) -> CalibrationCache:
    """One calibration cache for the whole test session (first build is the slow part)."""
    return CalibrationCache(tmp_path_factory.mktemp("calibration-cache"))


@pytest.fixture(scope="session")
def default_config():
    return load_config()
