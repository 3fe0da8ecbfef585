"""The project's error types: every error soul_ao raises derives from :class:`SoulAOError`.

Messages name the offending key, array, topic, frame or file, so the user can act on them.
"""

from __future__ import annotations


class SoulAOError(Exception):
    """Base class of every error raised by soul_ao."""


class ConfigError(SoulAOError):
    """A configuration key is unknown, of the wrong type or has an impossible value."""


class ShapeError(SoulAOError, ValueError):
    """An array has the wrong size or shape for the component that received it."""


class NonFiniteError(SoulAOError, ValueError):
    """An array holds NaN or infinity where finite values are required."""


class CalibrationError(SoulAOError):
    """A calibration (interaction matrix, reconstructor, cache) is missing, stale or corrupt."""


class ParameterError(SoulAOError, ValueError):
    """A controller or component parameter is refused (length, range, stability limit)."""


class BagError(SoulAOError):
    """A bag is missing, corrupt, unwritable or lacks a topic."""


def check_vector(name: str, value, size: int | None = None):
    """Return ``value`` as a finite 1-D float64 array, or raise naming ``name``.

    Args:
        name: what the array is, used in the error message.
        value: array-like to check.
        size: required length, or None for any length.
    """
    import numpy as np

    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 1:
        raise ShapeError(f"{name}: expected a 1-D array, got shape {array.shape}")
    if size is not None and array.size != size:
        raise ShapeError(f"{name}: expected {size} values, got {array.size}")
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.isfinite(array))[0])
        raise NonFiniteError(f"{name}: non-finite value {array[bad]} at index {bad}")
    return array
