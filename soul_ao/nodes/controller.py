"""``controller``: SOUL's RTC: slopes -> B s -> per-mode leaky integrator -> M m.

Input ``slopes`` of frame ``k`` (wfs_camera) and ``asm_limits`` (asm). Outputs for frame ``k``, from
:class:`soul_ao.stages.ControllerStage`: ``actuator_commands`` (loop topic: c = M m, nm surface; the
ASM applies them from frame ``k + d``) and, in telemetry batches of ``telemetry.batch_frames``
frames, ``modal_measurement`` (B s, nm) and ``modal_command`` (m, nm).

Safety: the divergence guard (:mod:`soul_ao.physics.safety`) opens the loop when, loop closed, the
measured residual or the commands stay beyond their limits (``safety.*``) for ``trip_frames``
frames; the mirror is flattened (m = 0), ``loop_closed`` becomes false and a ``loop_opened`` event
gives frame and reason. Closing the loop again (``loop_closed: true``) is the operator's decision.

Pacing: ``lockstep`` (and ``paced``) processes frame ``k`` once its slopes are there *and* the ASM's ``asm_limits``
of frame ``k - 1`` has been seen: when the ASM refused command ``k - 1`` and opened the loop
(``limit_action: open_loop``), frame ``k`` is computed open, exactly as :class:`soul_ao.loop.LockstepLoop`
does. ``realtime`` processes slopes on arrival and reacts to ``asm_limits`` when it comes.

Live parameters (validated as a whole, with the loop's stability limit from
:mod:`soul_ao.physics.transfer`; applied at the next frame boundary):

=================== ============= ==========================================================
``gain``            double[n]     per-mode integrator gain g (n = controller.n_controlled of the configuration)
``forgetting_factor`` double[n]   per-mode forgetting factor f in (0, 1]
``gain_scale``      double        global factor on every gain (>= 0)
``loop_closed``     bool          close (true) or open (false) the loop; opening zeroes m
``n_controlled``    int           modes 0..n-1 controlled, the others held at 0
``reset``           bool          true = zero the integrators at the next frame (returns to false)
``profile``         string        a profile name (integrator, commissioning, fit_40x40_0.6, ...,
                                  soul_groups) or a YAML file ``{gain: x|[...], forgetting_factor:
                                  x|[...]}`` or ``{profile: name, gain: x}``; sets gain and f
``allow_unstable``  bool          accept gains beyond the stability limit
=================== ============= ==========================================================
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from soul_ao.errors import ParameterError
from soul_ao.nodes.base import LoopNode
from soul_ao.nodes.node_process import run_node
from soul_ao.physics.controller import load_profile, validate_gains
from soul_ao.physics.controller import per_mode as _per_mode
from soul_ao.stages import ControllerStage

#: asm_limits values: [stroke-clipped actuators, force-clipped actuators, loop opened (0/1)].
ASM_LIMITS_SIZE = 3


class ControllerNode(LoopNode):
    NODE_NAME = "controller"
    LIVE_PARAMETERS = ("gain", "forgetting_factor", "gain_scale", "loop_closed", "n_controlled", "reset",
                       "profile", "allow_unstable")

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.stage = ControllerStage(self.system)
        rtc = self.stage.controller
        self.n_modes = rtc.n_modes
        self.declare_live("gain", rtc.gain.tolist(), f"per-mode integrator gain ({self.n_modes} values)")
        self.declare_live("forgetting_factor", rtc.forgetting_factor.tolist(),
                          f"per-mode forgetting factor in (0, 1] ({self.n_modes} values)")
        self.declare_live("gain_scale", float(rtc.gain_scale), "global factor on every gain")
        self.declare_live("loop_closed", True, "loop closed (true) or open (false)")
        self.declare_live("n_controlled", int(rtc.n_controlled), f"controlled modes (0..{self.n_modes})")
        self.declare_live("reset", False, "true: zero the integrators at the next frame")
        self.declare_live("profile", self.config.controller.profile, "profile name or YAML file of gain and f")
        self.declare_live("allow_unstable", False, "accept gains beyond the stability limit")
        self.start_parameter_callbacks()
        self.array_publisher("actuator_commands")
        self.measurement_batch = self.telemetry_publisher("modal_measurement", (self.n_modes,), ("modes",))
        self.command_batch = self.telemetry_publisher("modal_command", (self.n_modes,), ("modes",))
        self.slopes: dict[int, np.ndarray] = {}
        self.limits_seen = -1
        self.open_requested_at: int | None = None
        self.start_frame: int | None = None
        self.next_frame: int | None = None
        self.subscribe_array("slopes", (rtc.n_slopes,), self.on_slopes)
        self.subscribe_array("asm_limits", (ASM_LIMITS_SIZE,), self.on_limits)
        self.get_logger().info(f"controller ready ({self.n_modes} modes, profile {self.config.controller.profile}, "
                               f"{self.pacing})")

    # --- parameters ------------------------------------------------------------------------------
    def resolve(self, changes: dict[str, Any], merged: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The (gain, forgetting factor) a change set leads to (a profile unless arrays are given too)."""
        if "profile" in changes:
            g, f = load_profile(str(changes["profile"]), self.n_modes, self.config.controller.gain)
            if "gain" in changes:
                g = _per_mode("gain", changes["gain"], self.n_modes)
            if "forgetting_factor" in changes:
                f = _per_mode("forgetting_factor", changes["forgetting_factor"], self.n_modes)
            return g, f
        return (_per_mode("gain", merged["gain"], self.n_modes),
                _per_mode("forgetting_factor", merged["forgetting_factor"], self.n_modes))

    def apply_initial(self, values: dict[str, Any]) -> None:
        changes = dict(values)
        changes.pop("reset")
        default_g, default_f = load_profile(self.config.controller.profile, self.n_modes, self.config.controller.gain)
        if values["profile"] == self.config.controller.profile:
            changes.pop("profile")
        else:                            # a parameter file named another profile: arrays it gave win
            if np.array_equal(values["gain"], default_g):
                changes.pop("gain")
            if np.array_equal(values["forgetting_factor"], default_f):
                changes.pop("forgetting_factor")
        self.apply_changes(changes, 0)
        if not values["loop_closed"]:
            self.stage.controller.open_loop()

    def validate_changes(self, changes: dict[str, Any], merged: dict[str, Any]) -> None:
        g, f = self.resolve(changes, merged)
        scale = float(merged["gain_scale"])
        if not (math.isfinite(scale) and scale >= 0):
            raise ParameterError(f"gain_scale must be finite and >= 0, got {scale}")
        n = int(merged["n_controlled"])
        if not 0 <= n <= self.n_modes:
            raise ParameterError(f"n_controlled must be in [0, {self.n_modes}], got {n}")
        if np.any(g < 0):
            i = int(np.flatnonzero(g < 0)[0])
            raise ParameterError(f"gain: mode {i} has a negative gain {g[i]}")
        effective = g * scale
        effective[n:] = 0.0
        validate_gains(effective, f, n_modes=self.n_modes, delay_frames=self.delay,
                       allow_unstable=bool(merged["allow_unstable"]))

    def apply_changes(self, changes: dict[str, Any], frame: int) -> None:
        rtc = self.stage.controller
        values = self.live_values()
        g, f = self.resolve(changes, values)
        rtc.allow_unstable = bool(values["allow_unstable"])
        if int(values["n_controlled"]) < rtc.n_controlled:
            rtc.n_controlled = int(values["n_controlled"])
        rtc.set_gains(g, f, float(values["gain_scale"]))
        if int(values["n_controlled"]) != rtc.n_controlled:
            rtc.n_controlled = int(values["n_controlled"])
        if "profile" in changes:
            self.set_internal({"gain": g.tolist(), "forgetting_factor": f.tolist()})
        if "loop_closed" in changes and bool(changes["loop_closed"]) != rtc.loop_closed:
            self.stage.guard.rearm()
            if changes["loop_closed"]:
                rtc.close_loop()
            else:
                rtc.open_loop()
        if changes.get("reset"):
            rtc.reset()
            self.set_internal({"reset": False})

    # --- frames ----------------------------------------------------------------------------------
    def on_limits(self, frame: int, values: np.ndarray, received_ns: int) -> None:
        if values[2] > 0 and (self.open_requested_at is None or frame > self.open_requested_at):
            self.open_requested_at = frame
        self.limits_seen = max(self.limits_seen, frame)
        self.run()

    def on_slopes(self, frame: int, slopes: np.ndarray, received_ns: int) -> None:
        if self.next_frame is not None and frame < self.next_frame:
            return
        self.slopes[frame] = slopes
        if self.next_frame is None:
            self.start_frame = self.next_frame = min(self.slopes)
            self.publish_event("started", self.next_frame, pacing=self.pacing)
        self.run()

    def run(self) -> None:
        while self.next_frame is not None:
            k = self.next_pending(self.slopes)
            if k is None:
                return
            if self.lockstep and k > self.start_frame and self.limits_seen < k - 1:
                return                                       # wait for the ASM's verdict on command k - 1
            self.step(k, self.slopes.pop(k))
            self.next_frame = k + 1
            if self.max_frames and self.next_frame >= self.max_frames:
                self.finish()
                return

    def step(self, k: int, slopes: np.ndarray) -> None:
        started = time.perf_counter()
        self.apply_pending(k)
        rtc = self.stage.controller
        if self.open_requested_at is not None and rtc.loop_closed:
            rtc.open_loop()
            self.set_internal({"loop_closed": False})
            self.get_logger().warning(f"frame {k}: loop OPENED: the ASM refused command {self.open_requested_at}")
            self.publish_event("loop_opened", k, reason=f"asm limit exceeded at command frame {self.open_requested_at}")
        self.open_requested_at = None
        result = self.stage.step(k, slopes)
        self.publish_array("actuator_commands", k, result.commands_nm, ("actuators",))
        if result.safety_trip is not None:
            self.set_internal({"loop_closed": False})
            self.get_logger().error(f"frame {k}: {result.safety_trip}; close it again with the loop_closed parameter")
            self.publish_event("loop_opened", k, reason=result.safety_trip)
        self.measurement_batch.add(k, result.modal_measurement_nm)
        self.command_batch.add(k, result.modal_command_nm)
        self.frame_done(k, started)


def main(args: list[str] | None = None) -> int:
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
