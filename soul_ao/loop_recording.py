"""Record an in-process :class:`~soul_ao.loop.LockstepLoop` run into a bag laid out as the graph's recorder lays it out.

The bag holds what the four nodes would have published, in the order they publish it, on the same
topics (namespace ``/soul`` by default) and with the same message layouts:

- loop topics, one message per frame: ``turbulence_modes``, ``turbulence_variance``, ``slopes``,
  ``actuator_commands``, ``actuator_positions`` (frames ``0 .. d-1`` flat, then ``k + d``),
  ``asm_limits`` (``[stroke-clipped, force-clipped, loop opened]`` under the command's frame ``k``)
  and ``turbulence_opd`` (every frame where the WFS reads the map, else as an image);
- telemetry batches of ``telemetry.batch_frames`` consecutive frames: ``residual_modes``, ``strehl``
  (``[Marechal SR, residual rms nm]``), ``modal_measurement``, ``modal_command``, ``actuator_forces``;
- decimated images every ``telemetry.image_every_frames`` frames: ``mirror_opd`` and, for the
  pyramid model, ``wfs_frame``;
- ``/parameter_events``: each node's parameter declarations at start (the common ``config_file``,
  ``overrides``, ``pacing``, ``max_frames`` and its live parameters with their starting values), and
  the changes a caller records with :meth:`LoopRecording.record_parameters`;
- ``<ns>/loop_events``: ``started`` per node, ``parameters`` (the frame a change took effect at),
  ``limits_exceeded``/``limits_ok`` and ``loop_opened`` as the nodes publish them;
  ``<ns>/loop_diagnostics``: one report per node at the end (frames, in-process rate).

Not recorded: ``/rosout`` (no ROS logger runs). Log and publish times are the wall-clock time at
which each message is written (strictly increasing), so they say when the run computed a frame, not
a real-time schedule. ``metadata.yaml`` ``custom_data`` holds the recorder's per-topic report (key
:data:`soul_ao.nodes.recorder.REPORT_KEY`), under :data:`SOURCE_KEY`, that the bag comes from the
in-process loop, with its configuration, and the run record as the graph's recorder writes it
(:mod:`soul_ao.bag.run_info`). Since the in-process loop and the lock-step graph give the
same bits for a seed, the two bags hold the same arrays frame for frame (``test_loop_recording``).
"""

from __future__ import annotations

import json
import os
import re
import time
from typing import Any, Callable, Sequence

import numpy as np
import yaml

from soul_ao.bag import schemas
from soul_ao.bag.run_info import RUN_KEY, build_run_record, dump_run
from soul_ao.bag.writer import BagWriter, qos_profile
from soul_ao.errors import BagError
from soul_ao.frame_messages import FrameTracker, encode_cdr, history_depth
from soul_ao.loop import FrameResult, LockstepLoop, RunSummary
from soul_ao.stages import needs_opd_map
from soul_ao.nodes.recorder import REPORT_KEY, TopicStats, default_output

#: custom_data key saying where the bag comes from (YAML: source, configuration, frames).
SOURCE_KEY = "soul_ao.loop_recording"
STRING = "std_msgs/msg/String"
PARAMETER_EVENT = "rcl_interfaces/msg/ParameterEvent"
PARAMETER_EVENTS_TOPIC = "/parameter_events"
#: History depths the graph's writers offer (soul_ao.nodes.base): events, diagnostics (array topics:
#: soul_ao.frame_messages.history_depth).
EVENTS_DEPTH, DIAGNOSTICS_DEPTH = 100, 10
#: rclpy's parameter-events publisher: reliable, keep-last 1000, volatile.
PARAMETER_EVENTS_DEPTH = 1000
#: rcl_interfaces/msg/ParameterType values of the parameter kinds the nodes declare.
_PARAMETER_TYPES = {bool: 1, int: 2, float: 3, str: 4}
_DOUBLE_ARRAY, _STRING_ARRAY = 8, 9
LOOP_TOPICS = ("turbulence_opd", "turbulence_modes", "turbulence_variance", "slopes", "actuator_commands",
               "actuator_positions", "asm_limits", "mirror_opd", "wfs_frame")
TELEMETRY_TOPICS = ("residual_modes", "strehl", "modal_measurement", "modal_command", "actuator_forces")


def node_parameters(loop: LockstepLoop) -> dict[str, dict[str, Any]]:
    """The live parameters each node of the graph declares, with the values this loop starts from."""
    config, rtc = loop.config, loop.controller
    atm, asm = config.atmosphere, config.asm
    return {
        "turbulence_source": {"seeing_arcsec": float(atm.seeing_arcsec),
                              "wind_speed_m_s": [float(l.wind_speed_m_s) for l in atm.layers],
                              "wind_direction_deg": [float(l.wind_direction_deg) for l in atm.layers]},
        "wfs_camera": {"magnitude_r": float(config.guide_star.magnitude_r),
                       "read_noise_e": float(config.detector.read_noise_e),
                       "excess_noise": bool(config.detector.excess_noise)},
        "controller": {"gain": rtc.gain.tolist(), "forgetting_factor": rtc.forgetting_factor.tolist(),
                       "gain_scale": float(rtc.gain_scale), "loop_closed": bool(rtc.loop_closed),
                       "n_controlled": int(rtc.n_controlled), "reset": False,
                       "profile": str(loop.profile),
                       "allow_unstable": False},
        "asm": {"stroke_limit_nm": float(asm.stroke_limit_nm), "force_limit_n": float(asm.force_limit_n),
                "limit_action": str(asm.limit_action), "mirror_opd_every": int(config.telemetry.image_every_frames)},
    }


class _Batch:
    """Consecutive frames of one telemetry topic, written as one message every ``size`` frames
    (as :class:`soul_ao.nodes.base.TelemetryBatch` publishes them)."""

    def __init__(self, recording: "LoopRecording", topic: str, labels: Sequence[str], size: int) -> None:
        self.recording, self.topic, self.labels, self.size = recording, topic, tuple(labels), max(int(size), 1)
        self.rows: list[np.ndarray] = []
        self.first = 0

    def add(self, frame: int, values: np.ndarray) -> None:
        if self.rows and frame != self.first + len(self.rows):
            self.flush()
        if not self.rows:
            self.first = frame
        self.rows.append(np.asarray(values, dtype=np.float32))
        if len(self.rows) == self.size:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            self.recording.write_array(self.topic, self.first, np.stack(self.rows), self.labels, batch=True)
            self.rows = []


class LoopRecording:
    """A bag being written from a :class:`LockstepLoop`: :meth:`add` each frame's result, then :meth:`close`.

    Args:
        loop: the loop (its configuration gives topics' sizes, batches and images).
        path: bag directory to create (must not exist); default ``bags/soul_<timestamp>``.
        namespace: topic namespace (the graph's default ``/soul``).
        exclude: regular expression (``re.search`` on the full topic name) of topics not recorded,
            e.g. ``turbulence_opd|mirror_opd`` for a small bag.
        config_file, overrides: what the nodes' common parameters would say (recorded as declared).
        max_frames: the run's length (the nodes' ``max_frames`` parameter; 0 = unknown).
        compression: MCAP chunk compression, ``none`` or ``zstd``.

    Raises:
        BagError: the bag path exists or cannot be created; a bad ``exclude`` expression.
    """

    def __init__(self, loop: LockstepLoop, path: str | os.PathLike[str] | None = None, *, namespace: str = "/soul",
                 exclude: str = "", config_file: str = "", overrides: Sequence[str] = (), max_frames: int = 0,
                 compression: str = "none") -> None:
        from rosbags.typesys import Stores, get_typestore

        try:
            self._exclude = re.compile(exclude) if exclude else None
        except re.error as err:
            raise BagError(f"exclude: bad regular expression {exclude!r}: {err}") from err
        self.loop = loop
        self.namespace = "/" + namespace.strip("/")
        self.path = str(path) if path else default_output()
        self.writer = BagWriter(self.path, compression=compression)
        self._store = get_typestore(Stores.ROS2_KILTED)
        self._last_ns = 0
        self._sequence: dict[str, int] = {}
        self.stats: dict[str, TopicStats] = {}
        self._start_s = time.perf_counter()
        self._was_clipping = False
        self._opened_reported = False
        self._trip_reported = False
        self.rows: list[dict[str, Any]] = []
        config = loop.config
        self.image_every = config.telemetry.image_every_frames
        self.pyramid = config.wfs.model == "pyramid"
        self.map_every_frame = needs_opd_map(loop.system)
        batch = config.telemetry.batch_frames
        self.batches = {name: _Batch(self, name, labels, batch) for name, labels in (
            ("residual_modes", ("modes",)), ("strehl", ("values",)), ("modal_measurement", ("modes",)),
            ("modal_command", ("modes",)), ("actuator_forces", ("actuators",)))}
        latched = dict(durability="transient_local")
        for name in LOOP_TOPICS:
            if name != "wfs_frame" or self.pyramid:
                every = self.image_every if name in ("mirror_opd", "wfs_frame") else 1
                self._declare(self.topic(name), schemas.FLOAT32_MULTI_ARRAY, depth=history_depth(every), **latched)
        for name in TELEMETRY_TOPICS:
            self._declare(self.topic(name), schemas.FLOAT32_MULTI_ARRAY, depth=history_depth(batch), **latched)
        self._declare(self.topic("loop_events"), STRING, depth=EVENTS_DEPTH, **latched)
        self._declare(self.topic("loop_diagnostics"), STRING, depth=DIAGNOSTICS_DEPTH, **latched)
        self._declare(PARAMETER_EVENTS_TOPIC, PARAMETER_EVENT, depth=PARAMETER_EVENTS_DEPTH)
        self.writer.custom_data[SOURCE_KEY] = yaml.safe_dump(
            {"source": "in-process LockstepLoop (soul_ao.loop_recording)", "max_frames": int(max_frames),
             "config": config.to_dict()}, sort_keys=False)
        common = {"config_file": str(config_file), "pacing": "lockstep", "max_frames": int(max_frames)}
        if overrides:
            common["overrides"] = [str(o) for o in overrides]
        started = {}
        for node, values in node_parameters(loop).items():
            self._parameter_event(node, {**common, **values}, new=True)
            started[self.node_name(node)] = {**common, **values}
        run = dump_run(build_run_record(config_file=str(config_file), overrides=overrides, pacing="lockstep",
                                        max_frames=max_frames, composition="in-process LockstepLoop", config=config,
                                        parameters=started, parameters_time_ns={n: self._last_ns for n in started},
                                        configuration_source="the in-process loop's"))
        self.writer.custom_data[RUN_KEY] = run
        self.writer.metadata_records[RUN_KEY] = {"run": run}
        for node in node_parameters(loop):
            self.event(node, "started", loop.frame, pacing="lockstep")
        if loop.frame == 0:                           # the ASM's flat shape of frames 0 .. d-1
            for mirror in loop.asm.initial():
                self._mirror(mirror)

    # -- topics and messages -----------------------------------------------------------------------
    def topic(self, name: str) -> str:
        return f"{self.namespace}/{name}"

    def wanted(self, topic: str) -> bool:
        return self._exclude is None or not self._exclude.search(topic)

    def _declare(self, topic: str, type_name: str, *, depth: int, durability: str = "volatile") -> None:
        if not self.wanted(topic):
            return
        self.writer.add_topic(topic, type_name, qos_profiles=[qos_profile(depth=depth, durability=durability)])
        stats = TopicStats(topic, type_name)
        if type_name == schemas.FLOAT32_MULTI_ARRAY:
            stats.tracker = FrameTracker(topic, infer_step=True)
        self.stats[topic] = stats

    def _now_ns(self) -> int:
        """Wall-clock time of a message, strictly after the previous one's."""
        self._last_ns = max(time.time_ns(), self._last_ns + 1)
        return self._last_ns

    def _write(self, topic: str, cdr: bytes, frames: tuple[int, int] | None = None) -> None:
        stats = self.stats[topic]
        seq = self._sequence[topic] = self._sequence.get(topic, 0) + 1
        now = self._now_ns()
        self.writer.write(topic, cdr, now, now, seq)
        stats.recorded += 1
        stats.bytes += len(cdr)
        if frames is not None and stats.tracker is not None:
            stats.frames += frames[1]
            for frame in range(frames[0], frames[0] + frames[1]):
                stats.tracker.observe(frame)

    def write_array(self, name: str, frame: int, array: np.ndarray, labels: Sequence[str], *,
                    batch: bool = False) -> None:
        """One frame-convention message (a batch: ``array``'s first axis is frames ``frame, ...``)."""
        topic = self.topic(name)
        if topic in self.stats:
            self._write(topic, encode_cdr(frame, array, labels, batch=batch),
                        (frame, int(np.shape(array)[0]) if batch else 1))

    def _string(self, topic: str, payload: dict[str, Any]) -> None:
        if topic in self.stats:
            data = json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_jsonable)
            msg = self._store.types[STRING](data=data)
            self._write(topic, bytes(self._store.serialize_cdr(msg, STRING)))

    def node_name(self, node: str) -> str:
        return f"{self.namespace}/{node}"

    def event(self, node: str, event: str, frame: int | None, **fields: Any) -> None:
        """One ``loop_events`` entry as a node publishes it: ``{"node", "event", "frame", "stamp_ns", ...}``."""
        self._string(self.topic("loop_events"), {"node": self.node_name(node), "event": event, "frame": frame,
                                                 "stamp_ns": time.time_ns(), **fields})

    def _parameter_event(self, node: str, values: dict[str, Any], *, new: bool) -> None:
        if PARAMETER_EVENTS_TOPIC not in self.stats:
            return
        types = self._store.types
        now = time.time_ns()
        parameters = [types["rcl_interfaces/msg/Parameter"](name=name, value=self._parameter_value(value))
                      for name, value in values.items()]
        msg = types[PARAMETER_EVENT](
            stamp=types["builtin_interfaces/msg/Time"](sec=now // 1_000_000_000, nanosec=now % 1_000_000_000),
            node=self.node_name(node), new_parameters=parameters if new else [],
            changed_parameters=[] if new else parameters, deleted_parameters=[])
        self._write(PARAMETER_EVENTS_TOPIC, bytes(self._store.serialize_cdr(msg, PARAMETER_EVENT)))

    def _parameter_value(self, value: Any) -> Any:
        fields: dict[str, Any] = dict(
            type=0, bool_value=False, integer_value=0, double_value=0.0, string_value="",
            byte_array_value=np.zeros(0, np.uint8), bool_array_value=np.zeros(0, bool),
            integer_array_value=np.zeros(0, np.int64), double_array_value=np.zeros(0, np.float64),
            string_array_value=[])
        if isinstance(value, (list, tuple, np.ndarray)):
            if all(isinstance(v, str) for v in value):
                fields.update(type=_STRING_ARRAY, string_array_value=[str(v) for v in value])
            else:
                fields.update(type=_DOUBLE_ARRAY, double_array_value=np.asarray(value, np.float64))
        else:
            kind = type(value) if type(value) in _PARAMETER_TYPES else float
            name = {bool: "bool_value", int: "integer_value", float: "double_value", str: "string_value"}[kind]
            fields.update({"type": _PARAMETER_TYPES[kind], name: kind(value)})
        return self._store.types["rcl_interfaces/msg/ParameterValue"](**fields)

    def record_parameters(self, node: str, changes: dict[str, Any], frame: int) -> None:
        """A live parameter change the caller made before ``frame``: the set (``/parameter_events``)
        and the frame it took effect at (``loop_events`` ``parameters``), as the graph records them."""
        self._parameter_event(node, changes, new=False)
        self.event(node, "parameters", frame, changes=changes)

    # -- frames --------------------------------------------------------------------------------------
    def _mirror(self, mirror) -> None:
        self.write_array("actuator_positions", mirror.frame, mirror.positions_nm, ("actuators",))
        self.batches["actuator_forces"].add(mirror.frame, mirror.forces_n)
        if self.image_every and mirror.frame % self.image_every == 0 and self.topic("mirror_opd") in self.stats:
            self.write_array("mirror_opd", mirror.frame, self.loop.asm.opd_map_nm(mirror.positions_nm),
                             ("rows", "columns"))

    def add(self, result: FrameResult) -> None:
        """Write one frame as the nodes publish it: source, WFS, controller, then ASM."""
        k = result.frame
        turbulence, wfs, rtc, applied = result.turbulence, result.wfs, result.controller, result.applied
        if self.map_every_frame or (self.image_every and k % self.image_every == 0):
            self.write_array("turbulence_opd", k, turbulence.opd_nm, ("rows", "columns"))
        self.write_array("turbulence_variance", k, turbulence.variance_nm2, ("values",))
        self.write_array("turbulence_modes", k, turbulence.modes_nm, ("modes",))
        self.write_array("slopes", k, wfs.slopes, ("slopes",))
        if wfs.detector_frame is not None and self.image_every and k % self.image_every == 0:
            self.write_array("wfs_frame", k, wfs.detector_frame, ("rows", "columns"))
        self.batches["residual_modes"].add(k, wfs.residual_modes_nm)
        self.batches["strehl"].add(k, np.array([wfs.strehl, wfs.residual_rms_nm]))
        self.write_array("actuator_commands", k, rtc.commands_nm, ("actuators",))
        if rtc.safety_trip is not None and not self._trip_reported:
            self._trip_reported = True
            self.event("controller", "loop_opened", k, reason=rtc.safety_trip)
        self.batches["modal_measurement"].add(k, rtc.modal_measurement_nm)
        self.batches["modal_command"].add(k, rtc.modal_command_nm)
        report = applied.report
        opened = bool(report.violated and self.loop.system.mirror.limit_action == "open_loop")
        self._mirror(applied)
        self.write_array("asm_limits", k, np.array([report.n_stroke_clipped, report.n_force_clipped, opened]),
                         ("values",))
        if report.violated != self._was_clipping:
            self._was_clipping = report.violated
            self.event("asm", "limits_exceeded" if report.violated else "limits_ok", k,
                       stroke_clipped=report.n_stroke_clipped, force_clipped=report.n_force_clipped,
                       action=self.loop.system.mirror.limit_action)
        if opened and not self._opened_reported:
            self._opened_reported = True
            self.event("asm", "loop_opened", k, reason="asm limits exceeded")

    def report_rows(self) -> list[dict[str, Any]]:
        """The recorder's per-topic report (messages, frames, missing, repeated)."""
        return [s.row() for s in sorted(self.stats.values(), key=lambda s: s.name)]

    def close(self) -> list[dict[str, Any]]:
        """Write the partly filled batches and the nodes' diagnostics, finish the bag; return the report rows."""
        for batch in self.batches.values():
            batch.flush()
        elapsed = max(time.perf_counter() - self._start_s, 1e-9)
        frames = self.loop.frame
        for node in node_parameters(self.loop):
            self._string(self.topic("loop_diagnostics"),
                         {"node": self.node_name(node), "pacing": "lockstep", "frame": frames - 1, "frames": frames,
                          "rate_hz": round(frames / elapsed, 2), "in_process": True})
        self.rows = self.report_rows()
        self.writer.custom_data[REPORT_KEY] = yaml.safe_dump(self.rows, sort_keys=False)
        self.writer.close()
        return self.rows

    def __enter__(self) -> "LoopRecording":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {value!r}")


def record_run(loop: LockstepLoop, n_frames: int, path: str | os.PathLike[str] | None = None, *,
               progress: Callable[[int, int], None] | None = None, **options: Any) -> tuple[RunSummary, LoopRecording]:
    """Run ``loop`` for ``n_frames`` frames, recording each into a bag; return (summary, the closed
    recording: its ``path`` and report ``rows``).

    ``options`` go to :class:`LoopRecording` (namespace, exclude, config_file, overrides, compression).
    """
    recording = LoopRecording(loop, path, max_frames=loop.frame + n_frames, **options)
    try:
        summary = loop.run(n_frames, progress, on_frame=recording.add)
    finally:
        recording.close()
    return summary, recording

