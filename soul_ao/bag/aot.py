"""Export a bag to ESO's AO Telemetry (AOT) format, the field's exchange standard, through ``aotpy``.

``soul-ao bag export BAG --aot FILE.fits`` writes one single-conjugate loop (``ao_mode`` SCAO):

- the system: LBT's main telescope (diameter, central obstruction, the pupil mask), the natural guide
  star (its R magnitude as metadata), the atmosphere the run was given (seeing at 500 nm, layer
  heights, weights, wind speeds and directions), the run's configuration (``AOSystem.config``: the
  merged configuration as one line of JSON, a FITS header value) and its mean per-frame SR at the science band;
- the WFS (a 4-sided ``Pyramid``, or a ``ShackHartmann``), its measurements: the recorded ``slopes``
  as ``t x 2 x s_v`` (SOUL's slope vector is ``[sx..., sy...]``), dimensionless;
- the ASM as a ``DeformableMirror`` (672 actuators, their coordinates in m, stroke in m), its
  commands: the recorded ``actuator_commands``, nm converted to m;
- the ``ControlLoop``: frame rate and delay (frames), closed unless the loop opened, the recorded
  ``modal_command`` as its modal coefficients (nm), and the controller's per-mode leaky integrator
  ``m(k) = f m(k-1) + g e(k)`` as time filters ``num = [g]``, ``den = [1, -f]`` (per mode, the
  gains in effect at the end of the recording); when the run's calibration is in the cache, the
  matrices ``measurements_to_modes`` (B, ``m x 2 x s_v``), ``modes_to_commands`` (M, ``a_v x m``) and
  ``modes_to_measurements`` (D, ``s_v x 2 x m``). Without it they are left out (and said so):
  the export never runs a calibration.

Every array topic is taken on the frames common to the loop topics exported (``Time``: their
frame numbers and receive times in s), so row ``k`` of each is the same loop frame.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from soul_ao.errors import BagError

#: Topic (under the namespace) -> what it becomes in the AOT file.
EXPORTED_TOPICS = ("slopes", "modal_command", "actuator_commands")
NM_TO_M = 1e-9


@dataclass
class AotExport:
    """What :func:`export_aot` wrote."""

    path: Path
    frames: tuple[int, int] = (0, 0)
    n_frames: int = 0
    matrices: str = ""                                   #: which calibration matrices, or why none
    notes: list[str] = field(default_factory=list)

    def describe(self) -> list[str]:
        return [f"wrote {self.path}: AOT (aotpy), frames {self.frames[0]}..{self.frames[1]} ({self.n_frames}), "
                f"WFS measurements, modal coefficients, ASM commands, loop parameters; matrices: {self.matrices}",
                *[f"  {n}" for n in self.notes]]


def _aligned(bag: Path, topics: dict[str, str]) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(frames common to every topic, their receive times in ns, each topic's rows on them)."""
    from soul_ao.bag.analysis import common_frames
    from soul_ao.bag.reader import read_arrays

    series = {key: read_arrays(bag, topic) for key, topic in topics.items()}
    frames = common_frames([s.frames for s in series.values()])
    if frames.size == 0:
        raise BagError(f"bag {bag}: no frame common to {', '.join(sorted(topics.values()))}")
    rows = {key: s.data[np.searchsorted(s.frames, frames)].reshape(frames.size, -1) for key, s in series.items()}
    first = next(iter(series.values()))
    times = first.log_time_ns[np.searchsorted(first.frames, frames)]
    return frames, times, rows


def _calibration(config: Any) -> tuple[dict[str, np.ndarray] | None, str]:
    """(B, M, D of the controlled modes, in words) from the calibration cache, or (None, why not)."""
    from soul_ao.bag.run_info import calibration_identity
    from soul_ao.physics.calibration import reconstructor
    from soul_ao.system import SoulSystem

    ident = calibration_identity(config)
    missing = [ident[k] for k in ("kl_basis", "interaction") if not (Path(ident["cache_dir"]) / ident[k]).is_file()]
    if missing:
        return None, (f"left out: the run's calibration ({', '.join(missing)}) is not in the cache "
                      f"{ident['cache_dir']} (soul-ao calibrate with the run's configuration makes it)")
    system = SoulSystem(config)
    n = config.controller.n_controlled
    d = np.asarray(system.interaction[:, :n], np.float64)
    return ({"B": reconstructor(system.interaction, n), "M": system.basis.modes_to_commands[:, :n], "D": d},
            f"B, M, D of the {n} controlled modes from the cache ({ident['interaction']})")


def export_aot(bag: str | os.PathLike[str], output: str | os.PathLike[str], *, namespace: str = "/soul",
               config_path: str | None = None, overrides: Sequence[str] = ()) -> AotExport:
    """Write the loop telemetry of ``bag`` as an AOT FITS file ``output`` (see the module docstring).

    Raises:
        BagError: the bag lacks the loop topics, ``output`` exists or cannot be written, or aotpy is
            not installed.
    """
    try:
        import aotpy
    except ImportError as err:
        raise BagError("bag export --aot needs aotpy (ESO's AOT library): pip install 'soul_ao[aot]' "
                       "(or pip install aotpy)") from err
    from soul_ao.bag.events import controller_state, loop_opened, read_parameter_timeline
    from soul_ao.bag.reader import open_bag
    from soul_ao.bag.run_info import analysis_config
    from soul_ao.physics.science import SCIENCE_BANDS_NM
    from soul_ao.system import controller_gains, make_pupil

    bag, out = Path(bag), Path(output)
    if out.exists():
        raise BagError(f"bag export: {out} exists; refusing to overwrite it")
    info = open_bag(bag)
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    topics = {name: f"{ns}/{name}" for name in EXPORTED_TOPICS}
    missing = [t for t in topics.values() if t not in info.topics]
    if missing:
        raise BagError(f"bag {bag} lacks {', '.join(missing)} (an AOT loop needs the WFS measurements, the modal "
                       f"and the actuator commands); its topics: {', '.join(sorted(info.topics))}")
    ac = analysis_config(bag, config_path, overrides)
    config = ac.config
    export = AotExport(out, notes=[f"configuration: {ac.note}"])
    frames, times_ns, rows = _aligned(bag, topics)
    export.frames, export.n_frames = (int(frames[0]), int(frames[-1])), int(frames.size)
    loop_time = aotpy.Time("loop time", timestamps=(times_ns / 1e9).tolist(), frame_numbers=frames.tolist())

    telescope = aotpy.MainTelescope("LBT", enclosing_diameter=config.telescope.diameter_m,
                                    obstruction_diameter=config.telescope.obscuration * config.telescope.diameter_m,
                                    pupil_mask=aotpy.Image("pupil mask", make_pupil(config).mask.astype(np.int16)))
    star = aotpy.NaturalGuideStar("NGS")
    slopes = rows["slopes"]
    if slopes.shape[1] % 2:
        raise BagError(f"bag {bag}: {topics['slopes']} has {slopes.shape[1]} values a frame, not [sx..., sy...]")
    n_sub = slopes.shape[1] // 2
    measurements = aotpy.Image("slopes", slopes.reshape(frames.size, 2, n_sub), time=loop_time)
    wfs_args = dict(source=star, n_valid_subapertures=n_sub, measurements=measurements,
                    wavelength=config.wfs.wavelength_nm * NM_TO_M,
                    detector=aotpy.Detector("WFS detector", readout_noise=config.detector.read_noise_e,
                                            frame_rate=config.loop.frame_rate_hz))
    if config.wfs.model == "shack_hartmann":
        wfs = aotpy.ShackHartmann("SOUL WFS (Shack-Hartmann model)", **wfs_args)
    else:
        wfs = aotpy.Pyramid(f"SOUL pyramid WFS ({config.wfs.model} model)", dimensions=2, n_sides=4,
                            modulation=config.wfs.modulation_lambda_over_d * config.wfs.wavelength_nm * NM_TO_M
                            / config.telescope.diameter_m, **wfs_args)
    from soul_ao.physics.asm import AdaptiveSecondary

    asm = AdaptiveSecondary(make_pupil(config), n_actuators=config.asm.n_actuators, coupling=config.asm.coupling)
    mirror = aotpy.DeformableMirror("LBT672 adaptive secondary", telescope=telescope,
                                    n_valid_actuators=config.asm.n_actuators,
                                    actuator_coordinates=[aotpy.Coordinates(float(x), float(y))
                                                          for x, y in zip(asm.x_m, asm.y_m)],
                                    stroke=config.asm.stroke_limit_nm * NM_TO_M)
    commands = rows["actuator_commands"].astype(np.float64) * NM_TO_M
    timeline = read_parameter_timeline(bag)
    n_modes = rows["modal_command"].shape[1]
    gd, fd = controller_gains(config, n_modes)
    state = controller_state(timeline, gd, fd)
    n = min(n_modes, state.gain.size)
    opened = loop_opened(bag, timeline)
    if opened is not None:
        export.notes.append(f"the loop opened at frame {opened[0]} ({opened[1]}): the loop is marked open")
    calibration, export.matrices = _calibration(config)
    matrices: dict[str, Any] = {}
    if calibration is not None:
        b, m, d = calibration["B"], calibration["M"], calibration["D"]
        matrices = dict(measurements_to_modes=aotpy.Image("B (slopes to modes)", b.reshape(b.shape[0], 2, n_sub)),
                        modes_to_commands=aotpy.Image("M (modes to actuator commands)", m),
                        modes_to_measurements=aotpy.Image("D (modes to slopes)",
                                                          d.reshape(2, n_sub, d.shape[1]).transpose(1, 0, 2)))
    loop = aotpy.ControlLoop(
        "SOUL modal loop", input_sensor=wfs, commanded_corrector=mirror, time=loop_time,
        closed=opened is None, framerate=config.loop.frame_rate_hz, delay=float(config.loop.delay_frames),
        commands=aotpy.Image("actuator commands", commands.astype(np.float32), unit="m", time=loop_time),
        modal_coefficients=aotpy.Image("modal commands", rows["modal_command"], unit="nm", time=loop_time),
        time_filter_num=aotpy.Image("leaky integrator numerator [g]", state.gain[:n, None].astype(np.float32)),
        time_filter_den=aotpy.Image("leaky integrator denominator [1, -f]",
                                    np.stack([np.ones(n), -state.forgetting_factor[:n]], axis=1).astype(np.float32)),
        **matrices)
    atm = config.atmosphere
    layers = [(lay.altitude_m, lay.weight, lay.wind_speed_m_s, lay.wind_direction_deg) for lay in atm.layers]
    atmosphere = aotpy.AtmosphericParameters(
        "the run's atmosphere", wavelength=500 * NM_TO_M, seeing=[float(atm.seeing_arcsec)],
        layers_height=aotpy.Image("layer altitudes", np.array([[x[0] for x in layers]]), unit="m"),
        layers_relative_weight=aotpy.Image("layer Cn2 weights", np.array([[x[1] for x in layers]])),
        layers_wind_speed=aotpy.Image("layer wind speeds", np.array([[x[2] for x in layers]]), unit="m/s"),
        layers_wind_direction=aotpy.Image("layer wind directions", np.array([[x[3] for x in layers]]), unit="deg"))
    start = datetime.fromtimestamp(float(times_ns[0]) / 1e9, timezone.utc)
    end = datetime.fromtimestamp(float(times_ns[-1]) / 1e9, timezone.utc)
    system = aotpy.AOSystem(
        ao_mode="SCAO", name="SOUL (soul_ao emulator)", date_beginning=start, date_end=end,
        config=json.dumps(config.to_dict(), separators=(",", ":")),      # one ASCII line: a FITS header value
        strehl_wavelength=SCIENCE_BANDS_NM.get(config.science.band, 1650.0) * NM_TO_M,
        metadata=[aotpy.Metadatum("SOUL_BAG", bag.name, "the rosbag2 bag exported"),
                  aotpy.Metadatum("NGS_RMAG", float(config.guide_star.magnitude_r), "guide star R magnitude"),
                  aotpy.Metadatum("PROFILE", str(config.controller.profile), "controller gain profile")])
    system.main_telescope = telescope
    system.sources = [star]
    system.wavefront_sensors = [wfs]
    system.wavefront_correctors = [mirror]
    system.loops = [loop]
    system.atmosphere_params = [atmosphere]
    strehl = f"{ns}/strehl"
    if strehl in info.topics:
        from soul_ao.bag.reader import read_arrays

        sr = read_arrays(bag, strehl)
        keep = np.isin(sr.frames, frames)
        if keep.any():
            system.strehl_ratio = float(np.mean(sr.data[keep].reshape(int(keep.sum()), -1)[:, 0]))
    try:
        system.write_to_file(str(out))
    except OSError as err:
        raise BagError(f"bag export: cannot write {out}: {err.strerror or err}") from err
    return export
