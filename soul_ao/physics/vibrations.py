"""Telescope vibrations: narrow lines in the low-order modes (tip, tilt, focus) added to the turbulence.

Wind and machinery shake the telescope's structure: the optics tip and tilt (and defocus) at a few
resonance frequencies. At the LBT these are wind-excited, mainly piston, tip and tilt, "typically in
the order of several um and above 10 Hz" for the optical path difference between the two sides
(Boehm et al., "OVMS-plus at the LBT", SPIE 2016); no published tip-tilt spectrum of LBT was found,
so the lines a run uses are configuration (``disturbances.vibrations``), not measured LBT values.

Each line is a damped resonance of one KL mode driven by white noise, the standard model of a
vibration in AO control (e.g. Meimon et al. 2010): a second-order autoregressive process whose
poles are those of an oscillator of natural frequency ``f0`` and damping ratio ``zeta`` sampled at
the loop's frame time,

    x(k) = a1 x(k-1) + a2 x(k-2) + w(k),  a1 = 2 exp(-zeta w0 T) cos(w0 T sqrt(1 - zeta^2)),
    a2 = -exp(-2 zeta w0 T),

scaled so that its stationary rms is the line's amplitude (nm rms OPD of the mode) and started in
its stationary state. ``zeta = 0`` is a pure sinusoid of that rms with a random phase.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from soul_ao.errors import ConfigError


@dataclass(frozen=True)
class VibrationLine:
    """One line (``disturbances.vibrations[]`` of the configuration): a damped resonance of one KL mode.

    ``mode`` is the KL mode number (1 = tip, 2 = tilt), ``frequency_hz`` the resonance [Hz],
    ``amplitude_nm`` its rms [nm rms OPD of the mode], ``damping`` its damping ratio (0 = a sinusoid).
    """

    mode: int
    frequency_hz: float
    amplitude_nm: float
    damping: float = 0.0

    def __post_init__(self) -> None:
        if not self.mode >= 1:
            raise ConfigError(f"vibration mode must be >= 1 (KL mode number, 1 = tip, 2 = tilt), got {self.mode}")
        if not (self.frequency_hz > 0 and np.isfinite(self.frequency_hz)):
            raise ConfigError(f"vibration frequency_hz must be finite and > 0 Hz, got {self.frequency_hz}")
        if not (self.amplitude_nm >= 0 and np.isfinite(self.amplitude_nm)):
            raise ConfigError(f"vibration amplitude_nm must be finite and >= 0 nm rms, got {self.amplitude_nm}")
        if not 0 <= self.damping < 1:
            raise ConfigError(f"vibration damping must be in [0, 1) (0 = pure sinusoid), got {self.damping}")

    @property
    def mode_index(self) -> int:
        """The mode's 0-based index in the modal vectors."""
        return self.mode - 1


def ar2_coefficients(frequency_hz: float, damping: float, frame_time_s: float) -> tuple[float, float]:
    """(a1, a2) of the sampled damped oscillator."""
    w0t = 2 * np.pi * frequency_hz * frame_time_s
    decay = np.exp(-damping * w0t)
    return 2 * decay * np.cos(w0t * np.sqrt(1 - damping**2)), -decay**2


def ar2_stationary(a1: float, a2: float) -> tuple[float, float]:
    """Stationary variance and lag-1 covariance of the AR(2) process for a unit-variance drive."""
    variance = (1 - a2) / ((1 + a2) * ((1 - a2) ** 2 - a1**2))
    return variance, a1 * variance / (1 - a2)


class VibrationSource:
    """The vibration lines of a run, one modal value per line per frame (nm rms OPD).

    Deterministic for a seed; :meth:`step` gives frame 0, 1, ... in turn.
    """

    def __init__(self, lines: list[VibrationLine], frame_time_s: float, seed: int) -> None:
        nyquist = 0.5 / frame_time_s
        for line in lines:
            if line.frequency_hz >= nyquist:
                raise ConfigError(f"vibration at {line.frequency_hz} Hz: at or above the loop's Nyquist "
                                  f"frequency {nyquist:g} Hz")
        self.lines = list(lines)
        self.frame_time_s = frame_time_s
        self.frame = 0
        self.rng = np.random.default_rng([seed, 0x56494252])
        self._state = []            # per line: (a1, a2, drive std, x(k-1), x(k-2)) or (phase,) for sinusoids
        for line in self.lines:
            if line.damping == 0:
                self._state.append([self.rng.uniform(0, 2 * np.pi)])
                continue
            a1, a2 = ar2_coefficients(line.frequency_hz, line.damping, frame_time_s)
            variance, lag1 = ar2_stationary(a1, a2)
            drive = line.amplitude_nm / np.sqrt(variance)
            # (x(-1), x(-2)) drawn from the stationary joint distribution
            cov = drive**2 * np.array([[variance, lag1], [lag1, variance]])
            previous, before = self.rng.multivariate_normal(np.zeros(2), cov)
            self._state.append([a1, a2, drive, previous, before])

    @property
    def mode_indices(self) -> np.ndarray:
        return np.array([line.mode_index for line in self.lines], dtype=int)

    def step(self) -> np.ndarray:
        """The lines' values (nm rms OPD of their modes) at the current frame, then advance one frame."""
        values = np.empty(len(self.lines))
        t = self.frame * self.frame_time_s
        for i, (line, state) in enumerate(zip(self.lines, self._state)):
            if line.damping == 0:
                values[i] = np.sqrt(2) * line.amplitude_nm * np.cos(2 * np.pi * line.frequency_hz * t + state[0])
            else:
                a1, a2, drive, previous, before = state
                x = a1 * previous + a2 * before + drive * self.rng.standard_normal()
                state[3], state[4] = x, previous
                values[i] = x
        self.frame += 1
        return values
