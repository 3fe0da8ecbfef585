"""``turbulence_source``: the frozen-flow atmosphere, and the loop's frame clock.

Publishes for frame ``k``, from :class:`soul_ao.stages.TurbulenceStage`: ``turbulence_modes``
(modes; nm), ``turbulence_variance`` (1 value: the OPD's variance over the pupil, piston removed,
nm^2; with the modes it gives the fitting error) and ``turbulence_opd`` (rows, columns; nm OPD, 0
outside the pupil): every frame when the WFS needs the map (pyramid, Shack-Hartmann, a
mis-registered mirror: :func:`soul_ao.stages.needs_opd_map`), else every
``telemetry.image_every_frames`` frames, as an image (the fast model sees the modes and the variance).

Pacing:

- ``lockstep``: frame ``k`` is published once the ASM's ``actuator_positions`` of frame ``k`` has
  been seen (the shape the WFS needs to measure it), so at most ``d`` frames are in flight and no
  frame is ever dropped. Frame ``k + 1`` is computed right after ``k`` is published, while the rest
  of the loop works.
- ``paced``: lock-step (the same frames, bit for bit), with frame ``k`` also held until its
  wall-clock time ``t0 + k / loop.frame_rate_hz`` (``t0`` the release of the first frame): the loop
  runs at its rate whenever the machine can. A frame released more than one period after its time
  counts as ``behind`` in the diagnostics and re-anchors the clock (no burst to catch up): the
  loop then runs slower than asked, and only slower, never differently.
- ``realtime``: a timer at ``loop.frame_rate_hz`` publishes one frame per tick; a tick that comes
  later than one frame period after its due time counts as a missed deadline. The source reads
  ``actuator_positions`` only until its first frame is known (a wake-up per frame saved).

Start and rejoin: the first ``actuator_positions`` message seen (frame ``p``) sets the first frame
published, ``max(0, p - d + 1)``; on a fresh loop that is 0 (the ASM's initial flat frames), after a
restart of this node it is where the loop stands (the atmosphere is stepped forward to it with the
same seed, so the turbulence continues as if the node had not died; live changes of seeing and wind
are lost with the process). Frames the WFS has already measured are ignored by it.

Audience: with ``wait_for_subscribers = n`` (default 1) the first frame is held until one of this
node's topics has ``n`` subscribers (the WFS and ``n - 1`` observers: a recorder, a monitor), so
that they see the loop from frame 0 (``LoopGraph(observers=...)`` sets it). With
``wait_for_recorder`` (``LoopGraph(with_recorder=True)`` sets it) the first frame is also held until
every array topic of the loop has a reader of a node other than the loop's own (:data:`RECORDED_TOPICS`): the
recorder discovers each node on its own schedule (DDS discovery can take seconds), and a topic's
writer keeps only its last 100 frames for a reader that comes late. Held longer than
:data:`AUDIENCE_REPORT_S`, the node logs what it waits for, topic by topic, and who publishes each.

Live parameters: ``seeing_arcsec`` (double, ", at 500 nm), ``wind_speed_m_s`` and
``wind_direction_deg`` (double arrays, one value per layer).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from soul_ao.errors import ParameterError
from soul_ao.frame_messages import history_depth
from soul_ao.nodes.base import RECORDED_TOPICS, LoopNode
from soul_ao.nodes.node_process import run_node
from soul_ao.stages import TurbulenceFrame, TurbulenceStage, needs_opd_map

#: Seconds frame 0 may be held before the node says what it waits for (then again every as many).
AUDIENCE_REPORT_S = 5.0


class TurbulenceSourceNode(LoopNode):
    NODE_NAME = "turbulence_source"
    LIVE_PARAMETERS = ("seeing_arcsec", "wind_speed_m_s", "wind_direction_deg")
    HOLDS_FRAME_ZERO = True

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.stage = TurbulenceStage(self.system)
        atm = self.config.atmosphere
        self.n_layers = len(atm.layers)
        self.declare_live("seeing_arcsec", float(atm.seeing_arcsec), "seeing FWHM at 500 nm [arcsec]")
        self.declare_live("wind_speed_m_s", [float(l.wind_speed_m_s) for l in atm.layers], "wind speed per layer [m/s]")
        self.declare_live("wind_direction_deg", [float(l.wind_direction_deg) for l in atm.layers],
                          "wind direction per layer [deg]")
        self.start_parameter_callbacks()
        n = self.system.pupil.n_pixels
        self.opd_shape = (n, n)
        #: whether the WFS reads the OPD map every frame (else it is an image, every image_every frames)
        self.map_every_frame = needs_opd_map(self.system)
        self.array_publisher("turbulence_opd", history_depth(1 if self.map_every_frame else self.image_every))
        self.array_publisher("turbulence_modes")
        self.array_publisher("turbulence_variance")
        self.positions_seen = -1
        self.next_frame: int | None = None
        self.ready: TurbulenceFrame | None = None
        self.frame_time_s = self.config.loop.frame_time_s
        self.subscribe_array("actuator_positions", (self.system.asm.n_actuators,), self.on_positions)
        self.t0: float | None = None
        #: paced: frames released more than one period after their wall-clock time
        self.behind = 0
        self.wait_for_subscribers = int(self.declare_parameter("wait_for_subscribers", 1).value)
        self.audience_ready = self.wait_for_subscribers <= 0 and not self.wait_for_recorder
        self._audience_said = time.monotonic()
        self.get_logger().info(f"turbulence source ready ({self.pacing}, {self.config.loop.frame_rate_hz:g} Hz, "
                               f"seeing {atm.seeing_arcsec}\")")

    def start_timers(self) -> None:
        super().start_timers()
        if self.pacing == "realtime":
            self.timer = self.create_timer(self.frame_time_s, self.on_tick)
        elif self.pacing == "paced":                    # releases a frame whose inputs came before its time
            self.timer = self.create_timer(self.frame_time_s, self.on_pace_tick)
        if not self.audience_ready:
            self.audience_timer = self.create_timer(0.05, self.check_audience)

    def check_audience(self) -> None:
        """Hold the first frame until a topic of this node has ``wait_for_subscribers`` readers."""
        if self.audience_ready:
            return
        counts = [self.subscriber_count(t) for t in ("turbulence_opd", "turbulence_modes")]
        unread = self.unrecorded_topics() if self.wait_for_recorder else []
        if max(counts) >= self.wait_for_subscribers and not unread:
            self.audience_ready = True
            self.destroy_timer(self.audience_timer)
            self.get_logger().info(f"{max(counts)} subscribers: starting")
            if self.lockstep:
                self.release()
        elif time.monotonic() - self._audience_said >= AUDIENCE_REPORT_S:
            self._audience_said = time.monotonic()
            self.get_logger().warning(self.audience_awaited(max(counts), unread))

    def unrecorded_topics(self) -> list[str]:
        """The loop's array topics (resolved) that have no reliable DDS reader of a node other than the
        loop's own yet: what ``wait_for_recorder`` waits for.

        (By node name, not by count: a composed process serves its own readers without DDS, so
        how many loop readers DDS sees depends on the composition; a recorder composed into this
        process records the topics published here without a reader: the bus says whether it does.
        Reliable readers only: a
        best-effort observer, the live view, may match before the recorder and records nothing.)
        """
        images = ("mirror_opd", "wfs_frame") if self.config.wfs.model == "pyramid" else ("mirror_opd",)
        published = (*RECORDED_TOPICS, *(t for t in images if self.image_every))
        topics = [self.resolve_topic_name(t) for t in published if t in self.recorded_topics]

        def recorded(resolved: str) -> bool:
            if self.bus is not None and resolved in self.bus.published:   # published in this process
                return self.bus.recorded(resolved) or self.bus.recorder is None and self.recorder_reader(resolved)
            return self.recorder_reader(resolved)

        unread = [t for t in topics if not recorded(t)]
        return unread + [t for t in self.unrecorded_writers() if t not in unread]   # (and its own writers matched)

    def audience_awaited(self, subscribers: int, unread: list[str]) -> str:
        """What frame 0 is held for, in words: the subscribers missing, and for each topic the recorder
        does not read yet, who publishes it (a topic that nobody publishes is never recorded: a
        replacement node that leaves out a recorded topic holds the loop here)."""
        parts = []
        if subscribers < self.wait_for_subscribers:
            parts.append(f"{subscribers} of the {self.wait_for_subscribers} subscribers of turbulence_opd / "
                         "turbulence_modes (wait_for_subscribers)")
        published: dict[str, list[str]] = {}
        for topic in unread:
            writers = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                              for i in self.get_publishers_info_by_topic(topic)})
            published.setdefault(", ".join(writers), []).append(topic)
        for writers, topics in sorted(published.items(), key=lambda kv: kv[0] != ""):
            if writers:
                parts.append(f"a reliable reader besides the loop's (the recorder) on {', '.join(topics)}, "
                             f"published by {writers}")
            else:
                parts.append(f"a publisher and the recorder's reader on {', '.join(topics)}: no node publishes "
                             "them (a node that replaces a loop node must publish every recorded topic, or run "
                             "the graph without the recorder)")
        return "frame 0 held: waiting for " + "; and for ".join(parts)

    # --- parameters ------------------------------------------------------------------------------
    def validate_changes(self, changes: dict[str, Any], merged: dict[str, Any]) -> None:
        seeing = float(merged["seeing_arcsec"])
        if not (math.isfinite(seeing) and seeing > 0):
            raise ParameterError(f"seeing_arcsec must be finite and > 0 arcsec, got {seeing}")
        for name in ("wind_speed_m_s", "wind_direction_deg"):
            values = np.asarray(merged[name], dtype=np.float64)
            if values.shape != (self.n_layers,):
                raise ParameterError(f"{name}: expected {self.n_layers} values (one per layer), got {values.size}")
            if not np.all(np.isfinite(values)):
                raise ParameterError(f"{name}: holds NaN or infinity")
        if np.any(np.asarray(merged["wind_speed_m_s"]) < 0):
            raise ParameterError("wind_speed_m_s: speeds must be >= 0 m/s")

    def apply_changes(self, changes: dict[str, Any], frame: int) -> None:
        atm = self.stage.atmosphere
        if "seeing_arcsec" in changes and float(changes["seeing_arcsec"]) != atm.seeing_arcsec:
            atm.set_seeing(float(changes["seeing_arcsec"]))
        if "wind_speed_m_s" in changes or "wind_direction_deg" in changes:
            values = self.live_values()
            for i, (speed, direction) in enumerate(zip(values["wind_speed_m_s"], values["wind_direction_deg"])):
                layer = atm.layers[i]
                if speed != layer.wind_speed_m_s or direction != layer.wind_direction_deg:
                    atm.set_wind(i, float(speed), float(direction))

    # --- frames ----------------------------------------------------------------------------------
    def on_positions(self, frame: int, positions: np.ndarray, received_ns: int) -> None:
        if self.next_frame is None:
            self.start_at(max(0, frame - self.delay + 1))
            if not self.lockstep:       # real time needs only the first (where the loop stands)
                self.executor.create_task(self.stop_taking_positions)
        self.positions_seen = max(self.positions_seen, frame)
        if self.lockstep:
            self.release()

    def stop_taking_positions(self) -> None:
        """Real time: drop the DDS reader of ``actuator_positions`` once the start frame is known, so
        that no frame costs this process a wake-up for a message it does not use."""
        resolved = self.resolve_topic_name("actuator_positions")
        for subscription in [s for s in self.subscriptions if s.topic_name == resolved]:
            self.destroy_subscription(subscription)

    def start_at(self, frame: int) -> None:
        """Step the atmosphere (same seed) to ``frame`` and make it the next one published."""
        if frame > 0:
            self.get_logger().info(f"rejoining the loop at frame {frame}: stepping the atmosphere forward")
        while self.stage.frame < frame:
            self.stage.atmosphere.step()
        self.next_frame = frame
        self.prepare()
        self.publish_event("started", frame, pacing=self.pacing)

    def prepare(self) -> None:
        """Compute the next frame (live changes take effect at its boundary)."""
        if self.max_frames and self.stage.frame >= self.max_frames:
            self.ready = None
            return
        self.apply_pending(self.stage.frame)
        self.ready = self.stage.step()

    def publish_ready(self) -> None:
        started = time.perf_counter()
        frame = self.ready
        assert frame is not None
        if self.map_every_frame or self.image_due(frame.frame):
            self.publish_array("turbulence_opd", frame.frame, frame.opd_nm, ("rows", "columns"))
        self.publish_array("turbulence_variance", frame.frame, frame.variance_nm2, ("values",))
        self.publish_array("turbulence_modes", frame.frame, frame.modes_nm, ("modes",))
        self.frame_done(frame.frame, started)
        self.next_frame = frame.frame + 1
        self.prepare()
        if self.ready is None:
            self.finish()

    def release(self) -> None:
        """Publish every prepared frame whose mirror shape has been seen (lock-step) and, paced,
        whose wall-clock time has come."""
        while self.audience_ready and self.ready is not None and self.ready.frame <= self.positions_seen:
            if self.pacing == "paced" and not self.frame_time_reached(self.ready.frame):
                return                                  # the timer releases it at its time
            self.publish_ready()

    def frame_time_reached(self, frame: int) -> bool:
        """Paced: whether ``frame``'s wall-clock time has come; a frame more than one period past its
        time counts as behind and re-anchors the clock (the loop slows down, never bursts)."""
        if self.t0 is None:
            return False                    # the first frame waits for a tick, which sets the clock
        now = time.perf_counter()
        due = self.t0 + frame * self.frame_time_s
        if now < due:
            return False
        if now - due > self.frame_time_s:
            self.behind += 1
            self.t0 = now - frame * self.frame_time_s
        return True

    def on_pace_tick(self) -> None:
        """Paced: the frame clock. The first releasable frame's time is this tick's scheduled time, so
        that every later frame's time is a tick's scheduled time too (a timer fires at or after it)."""
        if self.t0 is None and self.audience_ready and self.ready is not None \
                and self.ready.frame <= self.positions_seen:
            until_next_s = (self.timer.time_until_next_call() or 0) * 1e-9
            tick = time.perf_counter() + min(until_next_s, self.frame_time_s) - self.frame_time_s
            self.t0 = tick - self.ready.frame * self.frame_time_s
        self.release()

    def on_tick(self) -> None:
        if self.ready is None or not self.audience_ready:
            return
        now = time.perf_counter()
        if self.t0 is None:
            self.t0 = now - self.ready.frame * self.frame_time_s
        due = self.t0 + self.ready.frame * self.frame_time_s
        if now - due > self.frame_time_s:
            self.missed += 1          # this frame is more than one period late: count it, re-anchor the clock
            self.t0 = now - self.ready.frame * self.frame_time_s
        self.publish_ready()

    def extra_diagnostics(self) -> dict[str, Any]:
        rate = self.config.loop.frame_rate_hz
        return {"frame_rate_hz": rate, **({"behind": self.behind} if self.pacing == "paced" else {})}


def main(args: list[str] | None = None) -> int:
    return run_node(TurbulenceSourceNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
