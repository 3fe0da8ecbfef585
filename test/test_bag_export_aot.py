"""``soul-ao bag export BAG --aot FILE.fits`` (issue 16 §2): read back by ESO's own library (aotpy), the
values equal to the bag's."""

from __future__ import annotations

import numpy as np
import pytest

from soul_ao.bag.reader import read_arrays
from soul_ao.cli import main as cli
from test_run_info import sim_bag  # noqa: F401 - the in-process run's bag (module-scoped fixture)

aotpy = pytest.importorskip("aotpy")


def test_aot_export_reads_back_in_aotpy_equal_to_the_bag(sim_bag, cache, tmp_path, capsys,  # noqa: F811
                                                         monkeypatch) -> None:
    from soul_ao.bag.events import controller_state, read_parameter_timeline
    from soul_ao.bag.run_info import read_run

    monkeypatch.setenv("SOUL_AO_CACHE", str(cache.directory))       # where the run's calibration is
    out = tmp_path / "run.fits"
    assert cli(["bag", "export", str(sim_bag), "--aot", str(out)]) == 0
    assert "matrices: B, M, D of the 50 controlled modes" in capsys.readouterr().out
    system = aotpy.AOSystem.read_from_file(str(out))
    (loop,), (wfs,), (mirror,) = system.loops, system.wavefront_sensors, system.wavefront_correctors
    slopes, modal, commands = (read_arrays(sim_bag, f"/soul/{t}") for t in ("slopes", "modal_command",
                                                                            "actuator_commands"))
    frames = np.intersect1d(np.intersect1d(slopes.frames, modal.frames), commands.frames)
    assert loop.time.frame_numbers == frames.tolist()
    pick = {s.topic: s.data[np.searchsorted(s.frames, frames)] for s in (slopes, modal, commands)}
    n_sub = slopes.data.shape[1] // 2                                    # [sx..., sy...] -> t x 2 x s_v
    assert np.array_equal(wfs.measurements.data, pick["/soul/slopes"].reshape(frames.size, 2, n_sub))
    assert wfs.n_valid_subapertures == n_sub and wfs.dimensions == 2
    assert np.array_equal(loop.modal_coefficients.data, pick["/soul/modal_command"])
    np.testing.assert_allclose(loop.commands.data, pick["/soul/actuator_commands"] * 1e-9, rtol=1e-6)   # nm -> m
    run = read_run(sim_bag).config()
    assert loop.framerate == run.loop.frame_rate_hz == 500.0 and loop.delay == run.loop.delay_frames
    assert loop.closed and mirror.n_valid_actuators == run.asm.n_actuators == len(mirror.actuator_coordinates)
    state = controller_state(read_parameter_timeline(sim_bag), None, None)
    np.testing.assert_allclose(loop.time_filter_num.data[:, 0], state.gain, rtol=1e-6)
    np.testing.assert_allclose(loop.time_filter_den.data[:, 1], -state.forgetting_factor, rtol=1e-6)
    assert loop.measurements_to_modes.data.shape == (run.controller.n_controlled, 2, n_sub)
    assert loop.modes_to_commands.data.shape == (run.asm.n_actuators, run.controller.n_controlled)
    assert system.main_telescope.enclosing_diameter == pytest.approx(run.telescope.diameter_m)
    assert system.atmosphere_params[0].seeing == [pytest.approx(run.atmosphere.seeing_arcsec)]
    # the recorded reconstructor applied to the exported measurements gives the recorded modal measurement
    measured = read_arrays(sim_bag, "/soul/modal_measurement")
    k = int(np.searchsorted(measured.frames, frames[10]))
    b = loop.measurements_to_modes.data.reshape(run.controller.n_controlled, -1)
    np.testing.assert_allclose(b @ wfs.measurements.data[10].ravel(), measured.data[k], rtol=1e-3, atol=1e-3)
    assert cli(["bag", "export", str(sim_bag), "--aot", str(out)]) == 2           # never overwrites
    assert "refusing to overwrite" in capsys.readouterr().err
