"""Calibration: the interaction matrix of a WFS on the KL modes, the reconstructor B, and their cache.

The interaction matrix D (slopes per nm rms of each mode) is measured by push-pull, as at the telescope:
``D[:, k] = (s(+a Z_k) - s(-a Z_k)) / (2 a)``. The reconstructor of the first N modes is the
least-squares inverse ``B = pinv(D[:, :N])``. Both, with the modal basis, are cached on disk under a key
that hashes the configuration they depend on; a cache file that is stale (other key, other format)
or corrupt (unreadable, wrong shapes, non-finite) is reported and rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from soul_ao.errors import CalibrationError
from soul_ao.physics.modal_basis import ModalBasis
from soul_ao.physics.pupil import Pupil

log = logging.getLogger(__name__)

CACHE_FORMAT = 3                       # bump when the meaning of cached arrays changes


def interaction_matrix(sense: Callable[[np.ndarray], np.ndarray], basis: ModalBasis, pupil: Pupil,
                       amplitude_nm: float) -> np.ndarray:
    """Push-pull interaction matrix, (n_slopes, n_modes), slopes per nm rms of OPD.

    Args:
        sense: noiseless WFS, OPD map in nm -> slope vector.
        amplitude_nm: push-pull amplitude, small enough for the WFS to be linear.
    """
    columns = []
    for k in range(basis.n_modes):
        shape = pupil.to_map(amplitude_nm * basis.modes_opd[:, k])
        columns.append((sense(shape) - sense(-shape)) / (2 * amplitude_nm))
    return np.stack(columns, axis=1)


def reconstructor(interaction: np.ndarray, n_controlled: int, rcond: float = 1e-3) -> np.ndarray:
    """Least-squares reconstructor B of the first ``n_controlled`` modes, (n_controlled, n_slopes)."""
    if not 1 <= n_controlled <= interaction.shape[1]:
        raise CalibrationError(f"n_controlled={n_controlled} outside 1..{interaction.shape[1]} calibrated modes")
    return np.linalg.pinv(interaction[:, :n_controlled], rcond=rcond)


def default_cache_dir() -> Path:
    """$SOUL_AO_CACHE, else $XDG_CACHE_HOME/soul_ao, else ~/.cache/soul_ao."""
    if os.environ.get("SOUL_AO_CACHE"):
        return Path(os.environ["SOUL_AO_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "soul_ao"


class CalibrationCache:
    """Arrays cached in ``<dir>/<name>-<key hash>.npz``, checked on every load."""

    def __init__(self, directory: str | Path | None = None) -> None:
        self.directory = Path(directory) if directory else default_cache_dir()
        #: name -> file of every entry this cache served or built (what a system built from it uses).
        self.used: dict[str, Path] = {}

    @staticmethod
    def key(description: dict) -> str:
        text = json.dumps({"format": CACHE_FORMAT, **description}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def path(self, name: str, key: str) -> Path:
        return self.directory / f"{name}-{key}.npz"

    def load(self, name: str, key: str, expected: dict[str, tuple[int, ...] | None]) -> dict[str, np.ndarray] | None:
        """Arrays of a valid entry, or None (missing, stale or corrupt: the reason is logged).

        Args:
            expected: array name -> required shape (None: any shape).
        """
        path = self.path(name, key)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            log.warning("calibration cache %s is corrupt (%s); rebuilding it", path, err)
            return None
        stored_key = str(arrays.pop("_key", ""))
        if stored_key != key:
            log.warning("calibration cache %s is stale (key %s, expected %s); rebuilding it", path, stored_key, key)
            return None
        digest = str(arrays.pop("_sha256", ""))
        if digest != _digest(arrays):
            log.warning("calibration cache %s fails its checksum; rebuilding it", path)
            return None
        for array_name, shape in expected.items():
            if array_name not in arrays:
                log.warning("calibration cache %s lacks %s; rebuilding it", path, array_name)
                return None
            if shape is not None and arrays[array_name].shape != shape:
                log.warning("calibration cache %s: %s has shape %s, expected %s; rebuilding it",
                            path, array_name, arrays[array_name].shape, shape)
                return None
            if not np.all(np.isfinite(arrays[array_name])):
                log.warning("calibration cache %s: %s holds non-finite values; rebuilding it", path, array_name)
                return None
        return arrays

    def save(self, name: str, key: str, arrays: dict[str, np.ndarray]) -> Path:
        """Write an entry atomically (temporary file then rename)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.path(name, key)
        fd, tmp = tempfile.mkstemp(dir=self.directory, suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as handle:      # a file object: np.savez would append ".npz" to a name
                np.savez(handle, _key=np.array(key), _sha256=np.array(_digest(arrays)), **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    def get_or_build(self, name: str, description: dict, build: Callable[[], dict[str, np.ndarray]],
                     expected: dict[str, tuple[int, ...] | None]) -> dict[str, np.ndarray]:
        """Load a valid entry, or build, save and return it."""
        key = self.key(description)
        self.used[name] = self.path(name, key)
        arrays = self.load(name, key, expected)
        if arrays is None:
            arrays = build()
            try:
                self.save(name, key, arrays)
            except OSError as err:
                log.warning("cannot write calibration cache in %s (%s); continuing without it", self.directory, err)
        return arrays


def _digest(arrays: dict[str, np.ndarray]) -> str:
    sha = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        sha.update(name.encode())
        sha.update(str(array.dtype).encode())
        sha.update(str(array.shape).encode())
        sha.update(array.tobytes())
    return sha.hexdigest()
