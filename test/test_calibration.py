"""Calibration: reconstruction of injected modes, and a cache that is never used when stale or corrupt."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from soul_ao.config import load_config
from soul_ao.physics.calibration import CalibrationCache, reconstructor
from soul_ao.errors import CalibrationError
from soul_ao.system import SoulSystem


@pytest.fixture(scope="module")
def system(cache):
    return SoulSystem.build(load_config(), cache)


def test_pyramid_reconstructs_injected_modes(system):
    """Small mode amplitudes through the diffractive pyramid come back through B within a few %."""
    n = system.config.controller.n_controlled
    b = reconstructor(system.wfs.interaction, n)
    rng = np.random.default_rng(5)
    amplitudes = np.zeros(system.basis.n_modes)
    amplitudes[:n] = rng.normal(0, 3.0, n) * np.sqrt(system.basis.variance_nm2[:n] / system.basis.variance_nm2[0]) * 20
    opd = system.pupil.to_map(system.basis.opd(amplitudes))
    measured = b @ system.wfs.pyramid.measure(opd, system.wfs.photons)
    error = np.linalg.norm(measured - amplitudes[:n]) / np.linalg.norm(amplitudes[:n])
    assert error < 0.05, f"relative reconstruction error {error:.3f}"
    for index in (0, 1, 9, 99, 299):                     # single modes, push of 10 nm
        single = np.zeros(system.basis.n_modes)
        single[index] = 10.0
        got = b @ system.wfs.pyramid.measure(system.pupil.to_map(system.basis.opd(single)), system.wfs.photons)
        assert got[index] == pytest.approx(10.0, rel=0.03)
        assert np.abs(np.delete(got, index)).max() < 0.5


def test_fast_model_matches_the_pyramid_in_its_linear_regime(system):
    """The linear model is the pyramid's own interaction matrix: on a small residual of the basis
    modes (12 nm rms, no light beyond them) both give the same slopes within 3%; at 4x that
    amplitude the pyramid's non-linearity (its optical gain falls) shows as a larger difference."""
    rng = np.random.default_rng(8)
    a = rng.normal(0, 0.5, system.basis.n_modes)

    def difference(coefficients):
        pyramid = system.wfs.pyramid.measure(system.pupil.to_map(system.basis.opd(coefficients)), system.wfs.photons)
        fast = system.wfs.linear.measure_modes(coefficients)
        return np.linalg.norm(fast - pyramid) / np.linalg.norm(pyramid)

    small, large = difference(a), difference(4 * a)
    assert small < 0.03
    assert large > 2 * small


def test_reconstructor_refuses_impossible_mode_count(system):
    with pytest.raises(CalibrationError, match="n_controlled"):
        reconstructor(system.wfs.interaction, system.basis.n_modes + 1)


def test_second_build_loads_the_cache(system, cache):
    again = SoulSystem.build(load_config(), cache)
    assert np.array_equal(again.wfs.interaction, system.wfs.interaction)
    assert np.array_equal(again.basis.modes_to_commands, system.basis.modes_to_commands)


def build_counter():
    calls = []

    def build():
        calls.append(1)
        return {"matrix": np.arange(6.0).reshape(2, 3)}
    return calls, build


def test_corrupt_cache_is_rebuilt_never_used(tmp_path, caplog):
    cache = CalibrationCache(tmp_path)
    calls, build = build_counter()
    expected = {"matrix": (2, 3)}
    cache.get_or_build("m", {"a": 1}, build, expected)
    cache.get_or_build("m", {"a": 1}, build, expected)
    assert len(calls) == 1                                    # second time from the cache
    path = cache.path("m", cache.key({"a": 1}))
    path.write_bytes(path.read_bytes()[:100])                 # truncated: a corrupt file
    with caplog.at_level(logging.WARNING):
        arrays = cache.get_or_build("m", {"a": 1}, build, expected)
    assert len(calls) == 2 and "corrupt" in caplog.text
    assert np.array_equal(arrays["matrix"], np.arange(6.0).reshape(2, 3))


def test_tampered_or_stale_cache_is_rebuilt(tmp_path, caplog):
    cache = CalibrationCache(tmp_path)
    calls, build = build_counter()
    expected = {"matrix": (2, 3)}
    key = cache.key({"a": 1})
    cache.get_or_build("m", {"a": 1}, build, expected)
    # same name, other content (a file written by another configuration or version)
    cache.save("m", "other-key", {"matrix": np.zeros((2, 3))})
    cache.path("m", "other-key").rename(cache.path("m", key))
    with caplog.at_level(logging.WARNING):
        cache.get_or_build("m", {"a": 1}, build, expected)
    assert len(calls) == 2 and "stale" in caplog.text
    # right key, altered values: the checksum catches it
    with np.load(cache.path("m", key)) as data:
        content = {k: data[k] for k in data.files}
    content["matrix"] = content["matrix"] + 1
    np.savez(cache.path("m", key), **content)
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        cache.get_or_build("m", {"a": 1}, build, expected)
    assert len(calls) == 3 and "checksum" in caplog.text


#: A system that calibrates in about a second (10x10 sub-apertures, 60 modes, the fast WFS model).
TINY = ("wfs.n_subapertures=10", "modes.n_modes=60", "controller.n_controlled=50", "wfs.model=fast")


def test_the_cache_directory_is_the_configurations_then_soul_ao_cache_then_xdg_then_home(tmp_path, monkeypatch):
    """calibration.cache_dir, else $SOUL_AO_CACHE, else $XDG_CACHE_HOME/soul_ao, else ~/.cache/soul_ao
    (an empty variable counts as unset); a system built so writes its entries there and nowhere else."""
    from soul_ao.physics.calibration import default_cache_dir

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("SOUL_AO_CACHE", "")
    monkeypatch.setenv("XDG_CACHE_HOME", "")
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "soul_ao"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "soul_ao"
    monkeypatch.setenv("SOUL_AO_CACHE", str(tmp_path / "env"))
    assert default_cache_dir() == tmp_path / "env"
    assert CalibrationCache().directory == tmp_path / "env"
    config = load_config(None, [*TINY, f"calibration.cache_dir={tmp_path / 'configured'}"])
    system = SoulSystem.build(config)
    assert system.cache.directory == tmp_path / "configured"
    assert system.cache.used and all(p.parent == tmp_path / "configured" and p.exists()
                                     for p in system.cache.used.values())
    assert not (tmp_path / "env").exists() and not (tmp_path / "xdg").exists()
