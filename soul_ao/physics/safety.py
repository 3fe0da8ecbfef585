"""The RTC's divergence guard: open the loop before a diverging loop drives the mirror to its limits.

A closed loop that is unstable (gains beyond the stability limit, or a real-time loop whose delay
grew because frames came late) grows exponentially, until the ASM's stroke and force limits clip
it: the mirror then holds a wrong shape at full stroke and the loop never recovers. A real RTC
watches its own signals; this guard watches two of them, each frame while the loop is closed:

- the measured modal residual ``|B s|`` (nm rms summed over the modes: what the WFS says is left);
- the actuator commands ``c = M m`` (nm rms over the actuators, surface: what the mirror is asked).

When either exceeds its limit (``safety.residual_limit_nm``, ``safety.command_limit_nm``) for
``safety.trip_frames`` frames in a row, :meth:`DivergenceGuard.check` returns the reason; the
controller stage then opens the loop, which zeroes ``m`` and so flattens the mirror. Closing the loop
again is an operator action (the ``loop_closed`` parameter), which re-arms the guard.
"""

from __future__ import annotations

import math

import numpy as np


class DivergenceGuard:
    """Counts consecutive frames beyond the limits; trips after ``trip_frames`` of them.

    Args:
        residual_limit_nm: limit on ``sqrt(sum((B s)^2))`` [nm].
        command_limit_nm: limit on ``sqrt(mean(c^2))`` [nm surface].
        trip_frames: consecutive frames beyond a limit that trip the guard.
    """

    def __init__(self, residual_limit_nm: float, command_limit_nm: float, trip_frames: int) -> None:
        if not (residual_limit_nm > 0 and command_limit_nm > 0 and trip_frames >= 1):
            raise ValueError("divergence guard: limits must be > 0 nm and trip_frames >= 1")
        self.residual_limit_nm = float(residual_limit_nm)
        self.command_limit_nm = float(command_limit_nm)
        self.trip_frames = int(trip_frames)
        self.frames_beyond = 0

    def check(self, modal_measurement_nm: np.ndarray, commands_nm: np.ndarray) -> str | None:
        """Account for one closed-loop frame; the reason when the guard trips, else None."""
        residual = math.sqrt(float(np.dot(modal_measurement_nm, modal_measurement_nm)))
        command = math.sqrt(float(np.dot(commands_nm, commands_nm)) / max(commands_nm.size, 1))
        if residual <= self.residual_limit_nm and command <= self.command_limit_nm:
            self.frames_beyond = 0
            return None
        self.frames_beyond += 1
        if self.frames_beyond < self.trip_frames:
            return None
        self.frames_beyond = 0
        return (f"loop diverging: measured residual {residual:.0f} nm rms (limit {self.residual_limit_nm:g}), "
                f"commands {command:.0f} nm rms (limit {self.command_limit_nm:g}) for {self.trip_frames} frames "
                "in a row: loop opened, mirror flattened")

    def rearm(self) -> None:
        """Forget the frames counted so far (the loop was opened or closed)."""
        self.frames_beyond = 0
