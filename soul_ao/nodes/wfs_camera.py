"""``wfs_camera``: the wavefront sensor and its detector (pyramid, Shack-Hartmann or the fast model).

Inputs: ``turbulence_modes``, ``turbulence_variance`` and (pyramid, Shack-Hartmann, a
mis-registered mirror: :func:`soul_ao.stages.needs_opd_map`) ``turbulence_opd`` of frame ``k``
(turbulence_source) and
``actuator_positions`` of frame ``k`` (asm: the shape held during frame ``k``, the command of frame
``k - d``). Outputs for frame ``k``, from :class:`soul_ao.stages.WfsStage`: ``slopes`` (loop topic,
every frame); telemetry in batches of ``telemetry.batch_frames`` frames: ``residual_modes`` (true
residual, nm), ``strehl`` ([Marechal SR at the science band, residual rms nm]); and, for the
pyramid model, ``wfs_frame`` (rows, columns; photo-electrons) every ``telemetry.image_every_frames``.

Pacing: ``lockstep`` (and ``paced``) measures frame ``k`` once all three inputs of frame ``k`` are there (buffered
by frame), in frame order; ``realtime`` measures each turbulence frame on arrival against the newest
mirror shape of a frame <= ``k``: a shape older than ``k`` (the command came after its deadline)
counts as ``late`` in the diagnostics.

A fresh (or restarted) node starts at the oldest frame whose inputs are all there and ignores
frames older than the one it expects next.

Live parameters: ``magnitude_r`` (guide star, mag), ``read_noise_e`` (e- rms), ``excess_noise``
(bool, EMCCD excess noise on/off). The detector-noise generator is seeded from the configuration.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from soul_ao.errors import ParameterError
from soul_ao.frame_messages import history_depth
from soul_ao.nodes.base import FrameBuffer, LoopNode
from soul_ao.nodes.node_process import run_node
from soul_ao.stages import TurbulenceFrame, WfsStage


class WfsCameraNode(LoopNode):
    NODE_NAME = "wfs_camera"
    LIVE_PARAMETERS = ("magnitude_r", "read_noise_e", "excess_noise")

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.stage = WfsStage(self.system)
        self.declare_live("magnitude_r", float(self.config.guide_star.magnitude_r), "guide-star R magnitude [mag]")
        self.declare_live("read_noise_e", float(self.config.detector.read_noise_e), "detector read noise [e- rms]")
        self.declare_live("excess_noise", bool(self.config.detector.excess_noise), "EMCCD excess noise on")
        self.applied = (float(self.config.guide_star.magnitude_r), float(self.config.detector.read_noise_e),
                        bool(self.config.detector.excess_noise))
        self.start_parameter_callbacks()
        n = self.system.pupil.n_pixels
        n_modes = self.system.basis.n_modes
        self.array_publisher("slopes")
        self.residual_batch = self.telemetry_publisher("residual_modes", (n_modes,), ("modes",))
        self.strehl_batch = self.telemetry_publisher("strehl", (2,), ("values",))
        self.pyramid = self.config.wfs.model == "pyramid"
        if self.pyramid:
            self.array_publisher("wfs_frame", history_depth(self.image_every))
        self.turbulence_inputs = ("modes", "variance", *(("opd",) if self.stage.needs_map else ()))
        self.buffer = FrameBuffer((*self.turbulence_inputs, "positions"))
        self.next_frame: int | None = None
        self.stamps: dict[int, int] = {}
        if self.stage.needs_map:
            self.subscribe_array("turbulence_opd", (n, n), lambda f, a, r: self.on_input("opd", f, a, r))
        self.subscribe_array("turbulence_modes", (n_modes,), lambda f, a, r: self.on_input("modes", f, a, r))
        self.subscribe_array("turbulence_variance", (1,), lambda f, a, r: self.on_input("variance", f, a, r))
        self.subscribe_array("actuator_positions", (self.system.asm.n_actuators,),
                             lambda f, a, r: self.on_input("positions", f, a, r))
        self.get_logger().info(f"WFS camera ready ({self.config.wfs.model} model, {self.pacing})")

    # --- parameters ------------------------------------------------------------------------------
    def validate_changes(self, changes: dict[str, Any], merged: dict[str, Any]) -> None:
        mag = float(merged["magnitude_r"])
        if not (math.isfinite(mag) and -5 <= mag <= 25):
            raise ParameterError(f"magnitude_r must be in [-5, 25] mag, got {mag}")
        noise = float(merged["read_noise_e"])
        if not (math.isfinite(noise) and noise >= 0):
            raise ParameterError(f"read_noise_e must be finite and >= 0 e-, got {noise}")

    def apply_changes(self, changes: dict[str, Any], frame: int) -> None:
        values = self.live_values()
        wfs = self.system.wfs
        state = (float(values["magnitude_r"]), float(values["read_noise_e"]), bool(values["excess_noise"]))
        if state == self.applied:
            return
        wfs.detector = dataclasses.replace(wfs.detector, read_noise_e=state[1], excess_noise=state[2])
        wfs.set_magnitude(state[0])     # flux, and the fast model's noise (from the new detector too)
        self.applied = state

    # --- frames ----------------------------------------------------------------------------------
    def on_input(self, name: str, frame: int, array: np.ndarray, received_ns: int) -> None:
        if self.next_frame is not None and frame < self.next_frame and not (name == "positions" and not self.lockstep):
            return                                          # already measured (a re-sent history frame)
        self.buffer.put(name, frame, array)
        if name == "modes":
            self.stamps[frame] = received_ns
        if self.lockstep:
            self.run_lockstep()
        else:
            self.run_realtime()

    def run_lockstep(self) -> None:
        if self.next_frame is None:
            first = self.buffer.first_complete()
            if first is None:
                return
            self.begin(first)
        while self.next_frame is not None and self.buffer.complete(self.next_frame):
            k = self.next_frame
            self.measure(k, self.buffer.pop("positions", k))
            self.next_frame = k + 1
            if self.max_frames and self.next_frame >= self.max_frames:
                self.finish()
                return

    def run_realtime(self) -> None:
        while True:
            if self.next_frame is None:
                first = self.buffer.first_complete(self.turbulence_inputs)
                if first is None or not self.buffer.data["positions"]:
                    return
                self.begin(first)
            k = self.next_frame
            if not self.buffer.complete(k, self.turbulence_inputs):
                newer = [f for f in self.buffer.data["modes"] if f > k
                         and all(f in self.buffer.data[name] for name in self.turbulence_inputs)]
                if not newer:
                    return
                self.missed += min(newer) - k                  # frames that never came
                k = self.next_frame = min(newer)
            held = [f for f in self.buffer.data["positions"] if f <= k]
            if not held:
                return
            newest = max(held)
            if newest < k:
                self.late += 1
            positions = self.buffer.data["positions"][newest]
            self.buffer.drop_before(newest, ("positions",))
            self.measure(k, positions)
            self.next_frame = k + 1
            if self.max_frames and self.next_frame >= self.max_frames:
                self.finish()
                return

    def begin(self, frame: int) -> None:
        self.next_frame = frame
        self.buffer.drop_before(frame)
        self.get_logger().info(f"measuring from frame {frame}")
        self.publish_event("started", frame, pacing=self.pacing)

    def measure(self, k: int, positions: np.ndarray) -> None:
        started = time.perf_counter()
        self.apply_pending(k)
        turbulence = TurbulenceFrame(k, self.buffer.pop("opd", k) if self.stage.needs_map else None,
                                     self.buffer.pop("modes", k), self.buffer.pop("variance", k))
        self.buffer.drop_before(k + 1, self.turbulence_inputs)
        self.stamps.pop(k, None)
        result = self.stage.measure(turbulence, positions)
        self.publish_array("slopes", k, result.slopes, ("slopes",))
        if result.detector_frame is not None and self.image_due(k):
            self.publish_array("wfs_frame", k, result.detector_frame, ("rows", "columns"))
        self.residual_batch.add(k, result.residual_modes_nm)
        self.strehl_batch.add(k, (result.strehl, result.residual_rms_nm))
        self.frame_done(k, started)


def main(args: list[str] | None = None) -> int:
    return run_node(WfsCameraNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
