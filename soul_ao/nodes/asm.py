"""``asm``: the adaptive secondary: commands -> limited positions, forces and the shape the WFS sees.

Input ``actuator_commands`` of frame ``k`` (controller). Outputs, from :class:`soul_ao.stages.AsmStage`:
``actuator_positions`` (loop topic; actuators; nm surface), ``actuator_forces`` (telemetry batches of
``telemetry.batch_frames`` frames; actuators; N) and ``mirror_opd`` (rows, columns; nm OPD the WFS
sees; every ``mirror_opd_every`` frames) under frame ``k + d`` (the frame from which the shape is
held), and ``asm_limits`` (loop topic: the controller waits for it in lock-step) under frame ``k``:
``[stroke-clipped actuators, force-clipped actuators, loop opened (0/1)]``. At start it publishes
the flat shape of frames ``0 .. d-1``.

The stroke and force limits are always enforced (:func:`soul_ao.physics.asm.apply_limits`): the
mirror never holds a shape beyond them. With ``limit_action: clip`` the command is clipped; with
``open_loop`` the mirror is flattened and ``asm_limits`` tells the controller to open the loop.
Clipping episodes (start, end) and loop openings are logged and published on ``loop_events``.

Commands are applied in frame order; a fresh (or restarted) node starts at the first command it
receives and ignores commands older than the one it expects next.

Live parameters: ``stroke_limit_nm`` (double, nm), ``force_limit_n`` (double, N), ``limit_action``
(``clip`` | ``open_loop``), ``mirror_opd_every`` (int: publish ``mirror_opd`` every N frames, 0 =
never; default ``telemetry.image_every_frames``; its 80x80 map is the largest message of the loop).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from soul_ao.config import LIMIT_ACTIONS
from soul_ao.errors import ParameterError
from soul_ao.frame_messages import history_depth
from soul_ao.nodes.base import LoopNode
from soul_ao.nodes.node_process import run_node
from soul_ao.stages import AsmStage, MirrorFrame


class AsmNode(LoopNode):
    NODE_NAME = "asm"
    LIVE_PARAMETERS = ("stroke_limit_nm", "force_limit_n", "limit_action", "mirror_opd_every")

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.stage = AsmStage(self.system)
        a = self.config.asm
        self.declare_live("stroke_limit_nm", float(a.stroke_limit_nm), "actuator stroke limit [nm]")
        self.declare_live("force_limit_n", float(a.force_limit_n), "actuator force limit [N]")
        self.declare_live("limit_action", a.limit_action, "clip | open_loop, when a command exceeds a limit")
        self.declare_live("mirror_opd_every", self.image_every, "publish mirror_opd every N frames (0 = never)")
        self.mirror_opd_every = self.image_every
        self.start_parameter_callbacks()
        for topic in ("actuator_positions", "asm_limits"):
            self.array_publisher(topic)
        self.array_publisher("mirror_opd", history_depth(self.image_every))     # one image stands for `every` frames
        self.forces_batch = self.telemetry_publisher("actuator_forces", (self.system.asm.n_actuators,),
                                                     ("actuators",))
        self.commands: dict[int, np.ndarray] = {}
        self.next_frame: int | None = None
        self.clipping = False
        self.clipped_frames = 0
        self.subscribe_array("actuator_commands", (self.system.asm.n_actuators,), self.on_commands)
        for mirror in self.stage.initial():
            self.publish_mirror(mirror)
        self.get_logger().info(f"ASM ready ({self.system.asm.n_actuators} actuators, limits "
                               f"{a.stroke_limit_nm:g} nm / {a.force_limit_n:g} N, {a.limit_action}, {self.pacing})")

    # --- parameters ------------------------------------------------------------------------------
    def validate_changes(self, changes: dict[str, Any], merged: dict[str, Any]) -> None:
        for name, unit in (("stroke_limit_nm", "nm"), ("force_limit_n", "N")):
            value = float(merged[name])
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be finite and > 0 {unit}, got {value}")
        if merged["limit_action"] not in LIMIT_ACTIONS:
            raise ParameterError(f"limit_action must be one of {', '.join(LIMIT_ACTIONS)}, got {merged['limit_action']!r}")
        if int(merged["mirror_opd_every"]) < 0:
            raise ParameterError(f"mirror_opd_every must be >= 0, got {merged['mirror_opd_every']}")

    def apply_changes(self, changes: dict[str, Any], frame: int) -> None:
        values = self.live_values()
        self.system.asm.stroke_limit_nm = float(values["stroke_limit_nm"])
        self.system.asm.force_limit_n = float(values["force_limit_n"])
        self.system.mirror.limit_action = str(values["limit_action"])
        self.mirror_opd_every = int(values["mirror_opd_every"])

    # --- frames ----------------------------------------------------------------------------------
    def on_commands(self, frame: int, commands: np.ndarray, received_ns: int) -> None:
        if self.next_frame is not None and frame < self.next_frame:
            return
        self.commands[frame] = commands
        if self.next_frame is None:
            self.next_frame = min(self.commands)
            self.publish_event("started", self.next_frame, pacing=self.pacing)
        while self.next_frame is not None:
            k = self.next_pending(self.commands)
            if k is None:
                return
            self.apply(k, self.commands.pop(k))
            self.next_frame = k + 1
            if self.max_frames and self.next_frame >= self.max_frames:
                self.finish()
                return

    def apply(self, k: int, commands: np.ndarray) -> None:
        started = time.perf_counter()
        self.apply_pending(k)
        was_open = self.system.mirror.opened_at_frame is not None
        mirror = self.stage.command(k, commands)
        report = mirror.report
        opened = bool(report is not None and report.violated and self.system.mirror.limit_action == "open_loop")
        self.publish_mirror(mirror)
        self.publish_array("asm_limits", k, np.array([report.n_stroke_clipped, report.n_force_clipped, opened]),
                           ("values",))
        if report.violated:
            self.clipped_frames += 1
        if report.violated != self.clipping:
            self.clipping = report.violated
            if report.violated:
                self.get_logger().warning(f"command frame {k}: beyond the limits ({report.n_stroke_clipped} stroke, "
                                          f"{report.n_force_clipped} force): "
                                          f"{'mirror flattened, loop opened' if opened else 'clipped'}")
            self.publish_event("limits_exceeded" if report.violated else "limits_ok", k,
                               stroke_clipped=report.n_stroke_clipped, force_clipped=report.n_force_clipped,
                               action=self.system.mirror.limit_action)
        if opened and not was_open:
            self.publish_event("loop_opened", k, reason="asm limits exceeded")
        self.frame_done(k, started)

    def publish_mirror(self, mirror: MirrorFrame) -> None:
        self.publish_array("actuator_positions", mirror.frame, mirror.positions_nm, ("actuators",))
        self.forces_batch.add(mirror.frame, mirror.forces_n)
        if self.mirror_opd_every and mirror.frame % self.mirror_opd_every == 0:
            self.publish_array("mirror_opd", mirror.frame, self.stage.opd_map_nm(mirror.positions_nm),
                               ("rows", "columns"))

    def extra_diagnostics(self) -> dict[str, Any]:
        return {"clipped_frames": self.clipped_frames, "loop_opened_at_frame": self.system.mirror.opened_at_frame}


def main(args: list[str] | None = None) -> int:
    return run_node(AsmNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
