"""The SOUL loop in one process, in lock-step: turbulence -> WFS -> RTC -> ASM, with the loop delay.

Frame ``k``: the atmosphere advances to ``phi(k)``; the WFS measures ``phi(k)`` minus the mirror
shape ``x(k)``; the RTC computes ``c(k)``; the ASM limits it and holds it from frame ``k + d`` on, so
``x(k) = c(k - d)`` with ``d = loop.delay_frames`` (``P(z) = z^-d`` in :mod:`.transfer`). The same seed
gives the same run, bit for bit. The ROS 2 nodes run exactly these stages, one per process.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from soul_ao.physics.controller import ModalController
from soul_ao.physics.science import ScienceCamera, marechal_strehl
from soul_ao.system import SoulSystem, make_atmosphere, make_controller, make_science

#: Mode ranges (1-based, inclusive) of the residual summary.
MODE_RANGES = ((1, 2), (3, 10), (11, 100), (101, 300), (301, 500), (501, 600))


def noise_rng(seed: int) -> np.random.Generator:
    """The detector-noise generator of a run; the WFS node uses the same one."""
    return np.random.default_rng([seed, 0x5750])


@dataclass
class FrameResult:
    """Everything one lock-step frame produced (the data the ROS topics carry)."""

    frame: int
    turbulence_opd_nm: np.ndarray
    positions_nm: np.ndarray            # mirror shape the WFS saw in this frame (c(k - d))
    slopes: np.ndarray
    modal_measurement_nm: np.ndarray    # B s
    modal_command_nm: np.ndarray        # m(k)
    commands_nm: np.ndarray             # c(k) = M m(k), before the ASM's limits
    applied_positions_nm: np.ndarray    # c(k) after the limits, held from frame k + d
    forces_n: np.ndarray                # forces of the positions the WFS saw
    residual_modes_nm: np.ndarray       # true residual, modal coefficients
    turbulence_modes_nm: np.ndarray
    n_clipped: int


@dataclass
class LoopStatistics:
    """Running sums for a run summary; frames before ``start_frame`` are not counted."""

    n_modes: int
    start_frame: int = 0
    frames: int = 0
    residual_sq_nm2: np.ndarray = field(init=False)
    turbulence_sq_nm2: np.ndarray = field(init=False)
    fitting_sq_nm2: float = 0.0
    force_sq_n2: float = 0.0
    force_samples: int = 0
    clipped_frames: int = 0

    def __post_init__(self) -> None:
        self.residual_sq_nm2 = np.zeros(self.n_modes)
        self.turbulence_sq_nm2 = np.zeros(self.n_modes)

    def add(self, result: FrameResult, fitting_var_nm2: float) -> None:
        if result.frame < self.start_frame:
            return
        self.frames += 1
        self.residual_sq_nm2 += result.residual_modes_nm**2
        self.turbulence_sq_nm2 += result.turbulence_modes_nm**2
        self.fitting_sq_nm2 += fitting_var_nm2
        self.force_sq_n2 += float(result.forces_n @ result.forces_n)
        self.force_samples += result.forces_n.size
        self.clipped_frames += result.n_clipped > 0

    @property
    def residual_rms_nm(self) -> float:
        """Rms residual OPD over the pupil: modal residual plus fitting error (piston excluded)."""
        n = max(self.frames, 1)
        return float(np.sqrt((self.residual_sq_nm2.sum() + self.fitting_sq_nm2) / n))

    def mode_range_rms_nm(self, first: int, last: int) -> float:
        """Rms residual of modes ``first..last`` (1-based), summed over the modes."""
        n = max(self.frames, 1)
        return float(np.sqrt(self.residual_sq_nm2[first - 1:last].sum() / n))

    @property
    def force_rms_n(self) -> float:
        return float(np.sqrt(self.force_sq_n2 / max(self.force_samples, 1)))


class LockstepLoop:
    """The whole loop, one frame per :meth:`step`."""

    def __init__(self, system: SoulSystem, controller: ModalController | None = None, *,
                 discard_frames: int = 0) -> None:
        self.system = system
        config = system.config
        self.config = config
        self.atmosphere = make_atmosphere(config, system.pupil)
        self.controller = controller or make_controller(config, system.basis, system.wfs.interaction)
        self.science: ScienceCamera = make_science(config, system.pupil)
        self.rng = noise_rng(config.seed)
        self.delay = config.loop.delay_frames
        self.frame = 0
        n_act = system.asm.n_actuators
        self._pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._current = (np.zeros(n_act), np.zeros(n_act))       # positions (nm), their forces (N)
        self.stats = LoopStatistics(system.basis.n_modes, start_frame=discard_frames)
        self.last_strehl: float | None = None

    def mirror_at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Mirror positions and forces held at ``frame``: the last command due at or before it (0 at start)."""
        if frame in self._pending:
            self._current = self._pending.pop(frame)
        return self._current

    def step(self) -> FrameResult:
        k = self.frame
        system = self.system
        turbulence = self.atmosphere.step()
        positions, forces = self.mirror_at(k)
        turbulence_vector = turbulence[system.pupil.mask]
        turbulence_modes = system.basis.project(turbulence_vector)
        residual_modes = system.wfs.residual_modes(turbulence_modes, positions)
        slopes = system.wfs.measure(turbulence, positions, self.rng, residual_modes_nm=residual_modes)
        commands = self.controller.step(slopes)
        report = system.mirror.apply(k, commands)
        if system.mirror.opened_at_frame is not None and self.controller.loop_closed:
            self.controller.open_loop()
            self.controller.reset()
        self._pending[k + self.delay] = (report.positions_nm, report.forces_n)
        result = FrameResult(
            frame=k, turbulence_opd_nm=turbulence, positions_nm=positions, slopes=slopes,
            modal_measurement_nm=self.controller.modal_measurement.copy(),
            modal_command_nm=self.controller.modal_command.copy(), commands_nm=commands,
            applied_positions_nm=report.positions_nm, forces_n=forces,
            residual_modes_nm=residual_modes, turbulence_modes_nm=turbulence_modes,
            n_clipped=report.n_stroke_clipped + report.n_force_clipped)
        piston_free = turbulence_vector - turbulence_vector.mean()
        fitting = max(float(piston_free @ piston_free) / piston_free.size - float(turbulence_modes @ turbulence_modes), 0.0)
        self.stats.add(result, fitting)
        if k >= self.stats.start_frame and (k - self.stats.start_frame) % self.config.science.psf_every_frames == 0:
            residual_map = turbulence - system.asm.opd_map_nm(positions)
            self.last_strehl = self.science.add(residual_map)
        self.frame += 1
        return result

    def run(self, n_frames: int, progress: Callable[[int, int], None] | None = None) -> "RunSummary":
        start = time.perf_counter()
        for i in range(n_frames):
            self.step()
            if progress is not None:
                progress(i + 1, n_frames)
        elapsed = time.perf_counter() - start
        return RunSummary.from_loop(self, n_frames / elapsed if elapsed > 0 else float("inf"))


@dataclass(frozen=True)
class RunSummary:
    """The figures ``soul-ao sim`` prints."""

    frames: int
    counted_frames: int
    wfs_model: str
    science_wavelength_nm: float
    long_exposure_strehl: float
    marechal_strehl: float
    residual_rms_nm: float
    mode_range_rms_nm: dict[str, float]
    force_rms_n: float
    clipped_frames: int
    loop_opened_at_frame: int | None
    frames_per_s: float

    @classmethod
    def from_loop(cls, loop: LockstepLoop, frames_per_s: float) -> "RunSummary":
        stats = loop.stats
        n_modes = stats.n_modes
        ranges = {f"{a}-{min(b, n_modes)}": stats.mode_range_rms_nm(a, min(b, n_modes))
                  for a, b in MODE_RANGES if a <= n_modes}
        wavelength = loop.science.wavelength_nm
        return cls(frames=loop.frame, counted_frames=stats.frames, wfs_model=loop.config.wfs.model,
                   science_wavelength_nm=wavelength,
                   long_exposure_strehl=loop.science.long_exposure_strehl if loop.science.n_frames else float("nan"),
                   marechal_strehl=marechal_strehl(stats.residual_rms_nm, wavelength),
                   residual_rms_nm=stats.residual_rms_nm, mode_range_rms_nm=ranges, force_rms_n=stats.force_rms_n,
                   clipped_frames=stats.clipped_frames, loop_opened_at_frame=loop.system.mirror.opened_at_frame,
                   frames_per_s=frames_per_s)

    def format(self) -> str:
        lines = [f"frames: {self.frames} ({self.counted_frames} counted), WFS model: {self.wfs_model}",
                 f"long-exposure SR at {self.science_wavelength_nm:.0f} nm: {self.long_exposure_strehl:.3f}"
                 f"  (Marechal estimate {self.marechal_strehl:.3f})",
                 f"residual rms: {self.residual_rms_nm:.1f} nm (modal + fitting)"]
        lines += [f"  modes {name:>9}: {rms:8.1f} nm" for name, rms in self.mode_range_rms_nm.items()]
        lines.append(f"actuator force rms: {self.force_rms_n * 1e3:.2f} mN; frames with clipped commands: "
                     f"{self.clipped_frames}")
        if self.loop_opened_at_frame is not None:
            lines.append(f"ASM limits exceeded: loop OPENED at frame {self.loop_opened_at_frame}")
        lines.append(f"speed: {self.frames_per_s:.0f} frames/s")
        return "\n".join(lines)
