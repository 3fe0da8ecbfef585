"""The four loop stages as the ROS 2 nodes run them, one per process, and the in-process loop runs them.

Each stage consumes and produces exactly what crosses a topic: float32 arrays tagged with a frame
index. Running the stages in one process with those float32 hand-overs gives, for a seed, the same
numbers bit for bit as the node graph in lock-step.

Frame convention: the turbulence of frame ``k`` is measured by the WFS against the mirror shape of
frame ``k``; the controller's command computed from it carries frame ``k``; the ASM applies it from
frame ``k + d`` and publishes its positions, forces and shape under frame ``k + d``. The ASM holds a
flat shape for frames ``0 .. d-1``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from soul_ao.errors import ShapeError
from soul_ao.physics.asm import LimitReport
from soul_ao.physics.controller import ModalController
from soul_ao.physics.safety import DivergenceGuard
from soul_ao.physics.science import marechal_strehl, SCIENCE_BANDS_NM
from soul_ao.system import SoulSystem, make_atmosphere, make_controller, make_vibrations

log = logging.getLogger(__name__)


def transported(array: np.ndarray) -> np.ndarray:
    """What an array becomes on a Float32MultiArray topic."""
    return np.asarray(array, dtype=np.float32)


def noise_rng(seed: int) -> np.random.Generator:
    """The detector-noise generator of a run, the same in the WFS node and the in-process loop."""
    return np.random.default_rng([seed, 0x5750])


@dataclass(frozen=True)
class TurbulenceFrame:
    """Output of the turbulence source for one frame."""

    frame: int
    opd_nm: np.ndarray | None   # float32 (n_pixels, n_pixels), 0 outside the pupil (None: a WFS that needs no map)
    modes_nm: np.ndarray        # float32 (n_modes,), KL coefficients of the OPD
    #: float32 (1,): the OPD's variance over the pupil (piston removed), nm^2: with the modes, the
    #: fitting error (what lies beyond them) that a WFS which sees only the modes needs
    variance_nm2: np.ndarray


def opd_variance_nm2(opd_nm: np.ndarray, valid_index: np.ndarray) -> np.ndarray:
    """The variance over the pupil pixels ``valid_index`` of an OPD map (piston removed), float64
    arithmetic, as float32 (1,) (what travels): the mean square of the map beyond its piston."""
    vector = opd_nm.reshape(-1).take(valid_index).astype(np.float64)
    vector -= vector.sum() / vector.size            # piston removed (np.mean's arithmetic)
    return np.array([vector @ vector / vector.size], dtype=np.float32)


def needs_opd_map(system: SoulSystem) -> bool:
    """Whether the WFS needs the turbulence's OPD map every frame: the pyramid and Shack-Hartmann
    propagate it; the fast model works on the modes and the variance, unless the mirror is
    mis-registered (the residual map's rms then needs the map: the mirror's shape is not all in the
    modes' span)."""
    return system.config.wfs.model != "fast" or system.wfs.misregistered


class TurbulenceStage:
    """Frozen-flow atmosphere and its KL coefficients, plus the telescope's vibration lines.

    In the daytime test (``disturbances.daytime``) the atmosphere is not in the light path (a
    calibration source): the OPD is flat but for the vibrations, and the ASM adds the turbulence.
    """

    def __init__(self, system: SoulSystem) -> None:
        self.system = system
        self.valid_index = np.flatnonzero(system.pupil.mask)
        self.atmosphere = make_atmosphere(system.config, system.pupil)
        self.daytime = system.config.disturbances.daytime.enabled
        self.vibrations = make_vibrations(system.config)
        self._vibration_maps: np.ndarray | None = None

    @property
    def frame(self) -> int:
        return self.atmosphere.frame

    def step(self) -> TurbulenceFrame:
        frame = self.atmosphere.frame
        self.atmosphere.advance()
        if self.daytime:
            opd = np.zeros(self.system.pupil.mask.shape, dtype=np.float32)
        else:
            opd = self.atmosphere.opd_nm(np.float32)        # 0 outside the pupil
        if self.vibrations is not None:
            opd += self.vibration_opd_nm(frame)
        return TurbulenceFrame(frame, opd, self.system.basis.project_map(opd), opd_variance_nm2(opd, self.valid_index))

    def vibration_opd_nm(self, frame: int) -> np.ndarray:
        """The vibration lines' OPD map at ``frame`` (float32; the modal coefficients follow by projection)."""
        if self._vibration_maps is None:
            basis, pupil = self.system.basis, self.system.pupil
            shapes = basis.opd_per_position @ basis.modes_to_commands[:, self.vibrations.mode_indices]
            self._vibration_maps = np.stack([pupil.to_map(np.asarray(shape).ravel()) for shape in shapes.T])
        while self.vibrations.frame < frame:            # a source that rejoins the loop skips ahead
            self.vibrations.step()
        values = self.vibrations.step()
        return np.tensordot(values, self._vibration_maps, axes=1).astype(np.float32)


@dataclass(frozen=True)
class WfsFrame:
    """Output of the WFS camera for one frame."""

    frame: int
    slopes: np.ndarray                  # float32 (n_slopes,)
    detector_frame: np.ndarray | None   # float32 (pixels, pixels), pyramid model only
    residual_modes_nm: np.ndarray       # float32 (n_modes,), true residual KL coefficients
    residual_rms_nm: float              # modal residual + fitting error, piston excluded
    strehl: float                       # Marechal estimate at the science wavelength


class WfsStage:
    """The WFS camera: residual of turbulence and mirror -> (detector frame) -> slopes."""

    def __init__(self, system: SoulSystem) -> None:
        self.system = system
        self.rng = noise_rng(system.config.seed)
        self.valid_index = np.flatnonzero(system.pupil.mask)
        self.science_wavelength_nm = SCIENCE_BANDS_NM[system.config.science.band]
        self.needs_map = needs_opd_map(system)

    def measure(self, turbulence: TurbulenceFrame, positions_nm: np.ndarray) -> WfsFrame:
        """Measure one frame; ``positions_nm`` is the mirror of the same frame (float32 from the ASM)."""
        wfs, mask = self.system.wfs, self.system.pupil.mask
        if self.needs_map and (turbulence.opd_nm is None or turbulence.opd_nm.shape != mask.shape):
            got = None if turbulence.opd_nm is None else turbulence.opd_nm.shape
            raise ShapeError(f"turbulence OPD map: expected shape {mask.shape}, got {got}")
        positions = np.asarray(positions_nm, dtype=np.float32)
        turbulence_modes = turbulence.modes_nm.astype(np.float64)
        residual_modes = wfs.residual_modes(turbulence_modes, positions)
        residual32 = transported(residual_modes)
        if wfs.misregistered:   # the mirror's shape is not all in the modes' span: the residual map's rms
            vector = turbulence.opd_nm.reshape(-1).take(self.valid_index).astype(np.float64)   # = opd[mask]
            vector -= 2.0 * wfs.asm.surface32_nm(positions).astype(np.float64)
            vector -= vector.sum() / vector.size        # piston removed (np.mean's arithmetic)
            variance, inside = float(vector @ vector) / vector.size, residual_modes
        else:                   # what the turbulence has beyond the modes is the fitting error
            variance, inside = float(turbulence.variance_nm2[0]), turbulence_modes
        fitting = max(variance - float(inside @ inside), 0.0)
        rms = float(np.sqrt(residual_modes @ residual_modes + fitting))
        if wfs.model == "fast":         # the linear model works on the residual's modal coefficients
            sensed = residual32 if wfs.optical_gain is None \
                else residual32 * wfs.optical_gain.mode_gains(rms).astype(np.float32)
            slopes = wfs.linear.measure_modes32(sensed, self.rng)
        else:
            slopes = transported(wfs.measure(turbulence.opd_nm.astype(np.float64), positions.astype(np.float64),
                                             self.rng))
        if wfs.reference_offset is not None:   # NCPA: the loop drives the residual to the offset
            slopes = slopes - wfs.reference_offset
        detector = None if wfs.last_frame is None else transported(wfs.last_frame)
        return WfsFrame(turbulence.frame, slopes, detector, residual32, rms,
                        marechal_strehl(rms, self.science_wavelength_nm))


@dataclass(frozen=True)
class ControllerFrame:
    """Output of SOUL's RTC for one frame."""

    frame: int
    modal_measurement_nm: np.ndarray    # float32 B s
    modal_command_nm: np.ndarray        # float32 m(k)
    commands_nm: np.ndarray             # float32 c(k) = M m(k), surface positions
    safety_trip: str | None = None      # why the divergence guard opened the loop at this frame


class ControllerStage:
    """SOUL's RTC: slopes -> B s -> leaky integrator -> M m, watched by the divergence guard."""

    def __init__(self, system: SoulSystem, controller: ModalController | None = None) -> None:
        self.system = system
        self.controller = controller or make_controller(system.config, system.basis, system.interaction)
        safety = system.config.safety
        self.guard = DivergenceGuard(safety.residual_limit_nm, safety.command_limit_nm, safety.trip_frames)

    def step(self, frame: int, slopes: np.ndarray) -> ControllerFrame:
        rtc = self.controller
        commands = rtc.step32(slopes)                  # float32, as the MVM makes them
        # (the guard sees the commands in float64, an exact conversion: the same sums as before)
        trip = self.guard.check(rtc.modal_measurement, commands.astype(np.float64)) if rtc.loop_closed else None
        if trip is not None:
            log.warning("frame %d: %s", frame, trip)
            rtc.open_loop()
            commands = np.zeros_like(commands)         # m = 0: the mirror is flattened from k + d
        return ControllerFrame(frame, transported(rtc.modal_measurement), transported(rtc.modal_command),
                               commands, trip)


@dataclass(frozen=True)
class MirrorFrame:
    """Output of the ASM: the shape it holds from ``frame`` on."""

    frame: int
    positions_nm: np.ndarray    # float32 (n_actuators,), surface
    forces_n: np.ndarray        # float32 (n_actuators,)
    report: LimitReport | None  # what the safety did (None for the initial flat shape)


class DaytimeDisturbance:
    """The turbulence sequence the ASM adds to its own commands in the daytime test (Table 1).

    The same atmosphere (same seed) that the turbulence source would put in the light path at night,
    projected on the first ``disturbances.daytime.n_modes`` KL modes and turned into the mirror shape
    that makes the opposite OPD: the WFS then sees the turbulence's modes, and the mirror spends its
    stroke and force on the disturbance plus the correction, as SOUL's ASM did.
    """

    def __init__(self, system: SoulSystem) -> None:
        self.system = system
        self.valid_index = np.flatnonzero(system.pupil.mask)
        self.atmosphere = make_atmosphere(system.config, system.pupil)
        n = system.config.disturbances.daytime.n_modes or system.basis.n_modes
        self.n_modes = n
        self.modes_to_positions = -system.basis.modes_to_commands[:, :n]

    def positions_nm(self, frame: int) -> np.ndarray:
        """Surface positions (nm, float64) of the disturbance at ``frame`` (frames asked in increasing order)."""
        if self.atmosphere.frame > frame + 1:
            raise ValueError(f"daytime disturbance: frame {frame} is behind the sequence (at {self.atmosphere.frame - 1})")
        while self.atmosphere.frame < frame + 1:
            self.atmosphere.advance()
        modes = self.system.basis.project_map(self.atmosphere.opd_nm(np.float32))[:self.n_modes]
        return self.modes_to_positions @ modes.astype(np.float64)


class AsmStage:
    """The ASM: command of frame k -> limited shape held from frame k + d (plus, in the daytime test,
    the disturbance of frame k + d, within the same limits)."""

    def __init__(self, system: SoulSystem) -> None:
        self.system = system
        self.delay = system.config.loop.delay_frames
        self.daytime = DaytimeDisturbance(system) if system.config.disturbances.daytime.enabled else None
        self._initial: list[MirrorFrame] | None = None

    def initial(self) -> list[MirrorFrame]:
        """The flat shape (or the daytime disturbance alone) held for frames 0 .. d-1, before any command."""
        zeros = np.zeros(self.system.asm.n_actuators, dtype=np.float32)
        if self.daytime is None:
            return [MirrorFrame(k, zeros, zeros, None) for k in range(self.delay)]
        if self._initial is None:       # computed once: the disturbance sequence only runs forward
            self._initial = []
            for k in range(self.delay):
                report = self.system.mirror.apply(k - self.delay, self.daytime.positions_nm(k))
                self._initial.append(MirrorFrame(k, transported(report.positions_nm), transported(report.forces_n),
                                                 report))
        return list(self._initial)

    def command(self, frame: int, commands_nm: np.ndarray) -> MirrorFrame:
        commands = np.asarray(commands_nm, dtype=np.float64)
        if self.daytime is not None:
            commands = commands + self.daytime.positions_nm(frame + self.delay)
        report = self.system.mirror.apply(frame, commands)
        return MirrorFrame(frame + self.delay, transported(report.positions_nm), transported(report.forces_n), report)

    def opd_map_nm(self, positions_nm: np.ndarray) -> np.ndarray:
        """The mirror's OPD as the WFS sees it (float32 map)."""
        surface = self.system.seen_asm.surface32_nm(positions_nm)
        opd = np.zeros(self.system.pupil.mask.shape, dtype=np.float32)
        opd[self.system.pupil.mask] = surface * np.float32(2.0)
        return opd

    def residual_nm(self, turbulence_opd_nm: np.ndarray, positions_nm: np.ndarray) -> np.ndarray:
        """Turbulence OPD minus the mirror's, on the valid pupil pixels, float64 (float32 inputs)."""
        mask = self.system.pupil.mask
        surface = self.system.seen_asm.surface32_nm(positions_nm)
        return turbulence_opd_nm[mask].astype(np.float64) - 2.0 * surface.astype(np.float64)

    @property
    def loop_opened_at_frame(self) -> int | None:
        return self.system.mirror.opened_at_frame
