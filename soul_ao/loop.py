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
from soul_ao.stages import (AsmStage, ControllerFrame, ControllerStage, MirrorFrame, TurbulenceFrame,
                            TurbulenceStage, WfsFrame, WfsStage)
from soul_ao.system import SoulSystem, make_science

#: Mode ranges (1-based, inclusive) of the residual summary.
MODE_RANGES = ((1, 2), (3, 10), (11, 100), (101, 300), (301, 500), (501, 600))


@dataclass
class FrameResult:
    """Everything one lock-step frame produced: the data the ROS topics carry."""

    turbulence: TurbulenceFrame
    mirror: MirrorFrame              # the shape the WFS saw in this frame (command of frame k - d)
    wfs: WfsFrame
    controller: ControllerFrame
    applied: MirrorFrame             # this frame's command after the ASM's limits, held from k + d

    @property
    def frame(self) -> int:
        return self.turbulence.frame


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

    def add(self, result: FrameResult) -> None:
        if result.frame < self.start_frame:
            return
        self.frames += 1
        residual = result.wfs.residual_modes_nm.astype(np.float64)
        self.residual_sq_nm2 += residual**2
        self.turbulence_sq_nm2 += result.turbulence.modes_nm.astype(np.float64) ** 2
        self.fitting_sq_nm2 += max(result.wfs.residual_rms_nm**2 - float(residual @ residual), 0.0)
        forces = result.mirror.forces_n.astype(np.float64)
        self.force_sq_n2 += float(forces @ forces)
        self.force_samples += forces.size
        report = result.applied.report
        self.clipped_frames += bool(report is not None and report.violated)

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
    """The whole loop, one frame per :meth:`step`: the four stages with their float32 hand-overs."""

    def __init__(self, system: SoulSystem, controller: ModalController | None = None, *,
                 discard_frames: int = 0) -> None:
        self.system = system
        self.config = system.config
        self.turbulence = TurbulenceStage(system)
        self.wfs = WfsStage(system)
        self.rtc = ControllerStage(system, controller)
        self.asm = AsmStage(system)
        self.science: ScienceCamera = make_science(self.config, system.pupil)
        self.frame = 0
        self._held = {m.frame: m for m in self.asm.initial()}
        self.safety_trip: tuple[int, str] | None = None     # (frame, reason) of the guard's first trip
        self.profile = str(self.config.controller.profile)   # the controller's profile (load_profile changes it)
        self.stats = LoopStatistics(system.basis.n_modes, start_frame=discard_frames)

    @property
    def controller(self) -> ModalController:
        return self.rtc.controller

    def load_profile(self, spec: str) -> None:
        """Set the controller's per-mode gain and forgetting factor from a profile name or YAML file, as
        the controller node's ``profile`` parameter does (:func:`soul_ao.physics.controller.load_profile`,
        ``controller.gain`` for a named profile without one); the set is checked against the loop's
        stability limit. ``profile`` then names it (what a recording declares).

        Raises:
            ParameterError: no such profile or file, a bad file, or gains the loop would not take.
        """
        from soul_ao.physics.controller import load_profile

        rtc = self.controller
        gain, forgetting = load_profile(str(spec), rtc.n_modes, self.config.controller.gain)
        rtc.set_gains(gain, forgetting)
        self.profile = str(spec)

    def step(self) -> FrameResult:
        k = self.frame
        turbulence = self.turbulence.step()
        mirror = self._held.pop(k)
        wfs = self.wfs.measure(turbulence, mirror.positions_nm)
        rtc = self.rtc.step(k, wfs.slopes)
        if rtc.safety_trip is not None and self.safety_trip is None:
            self.safety_trip = (k, rtc.safety_trip)
        applied = self.asm.command(k, rtc.commands_nm)
        if self.asm.loop_opened_at_frame is not None and self.controller.loop_closed:
            self.controller.open_loop()
        self._held[applied.frame] = applied
        self._held.setdefault(k + 1, mirror)          # the shape stays until a new one is due
        result = FrameResult(turbulence, mirror, wfs, rtc, applied)
        self.stats.add(result)
        if k >= self.stats.start_frame and (k - self.stats.start_frame) % self.config.science.psf_every_frames == 0:
            self.science.add(self.asm.residual_nm(turbulence.opd_nm, mirror.positions_nm))
        self.frame += 1
        return result

    def run(self, n_frames: int, progress: Callable[[int, int], None] | None = None, *,
            on_frame: Callable[[FrameResult], None] | None = None) -> "RunSummary":
        """Run ``n_frames`` frames; ``on_frame`` gets each frame's result (e.g. a bag recording)."""
        start = time.perf_counter()
        for i in range(n_frames):
            result = self.step()
            if on_frame is not None:
                on_frame(result)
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
    safety_trip: tuple[int, str] | None = None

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
                   clipped_frames=stats.clipped_frames, loop_opened_at_frame=loop.asm.loop_opened_at_frame,
                   frames_per_s=frames_per_s, safety_trip=loop.safety_trip)

    def format(self) -> str:
        lines = [f"frames: {self.frames} ({self.counted_frames} counted), WFS model: {self.wfs_model}",
                 f"long-exposure SR at {self.science_wavelength_nm:.0f} nm (peak of the science camera's mean PSF): "
                 f"{self.long_exposure_strehl:.3f}  (Marechal SR of the run's residual rms: {self.marechal_strehl:.3f})",
                 f"residual rms: {self.residual_rms_nm:.1f} nm (modal + fitting)"]
        lines += [f"  modes {name:>9}: {rms:8.1f} nm" for name, rms in self.mode_range_rms_nm.items()]
        lines.append(f"actuator force rms: {self.force_rms_n * 1e3:.2f} mN; frames with clipped commands: "
                     f"{self.clipped_frames}")
        if self.loop_opened_at_frame is not None:
            lines.append(f"ASM limits exceeded: loop OPENED at frame {self.loop_opened_at_frame}")
        if self.safety_trip is not None:
            lines.append(f"safety: loop OPENED at frame {self.safety_trip[0]}: {self.safety_trip[1]}")
        lines.append(f"speed: {self.frames_per_s:.0f} frames/s")
        return "\n".join(lines)
