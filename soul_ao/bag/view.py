"""``soul-ao bag view``: a recorded bag as the live view serves the running loop, in a companion MCAP.

A bag holds the loop's topics as recorded: telemetry in batches of ``telemetry.batch_frames``
frames, images as Float32MultiArrays. Opened in Foxglove with ``config/foxglove_layout.json`` the
image, histogram and per-mode panels show nothing (they read the live view's ``<topic>/image``,
``actuator_forces/histogram`` and one frame per message). :func:`export_view` writes, from the bag,
an MCAP holding the live view's channels, with the live view's schemas and encodings
(:func:`soul_ao.live_messages.channel_schema`) and messages made by the same functions
(:mod:`soul_ao.live_messages`):

- ``<ns>/<topic>`` for each of the live view's topics (:data:`~soul_ao.live_messages.DEFAULT_TOPICS`)
  the bag holds: ``std_msgs/msg/Float32MultiArray`` (cdr), one frame per message (a batch becomes
  its frames; a one-frame message is copied byte for byte);
- ``<topic>/image`` of each 2-D one: ``foxglove.RawImage`` (``mono8``, ``frame_id`` ``frame=<k>``);
- ``actuator_forces/histogram``: JSON ``soul_ao.ForceHistogram`` over the run's ``asm.force_limit_n``
  (the value the ASM node declared or was set to last, from ``/parameter_events`` and
  ``loop_events``; else the run's configuration);
- ``loop_events``, ``loop_diagnostics``: JSON, every message.

Log times: a message's frame gets the bag's log time of that message; the frames of a batch
(published together when its last frame is done) are spread over the time since the topic's
previous message, in proportion to their frame index (the first batch of a topic back from its log
time at the loop's frame rate), so a plot over time shows each frame where the loop computed it.
``rate_hz`` keeps, per channel, at most that many frames a second of loop time (frame index /
``loop.frame_rate_hz``), as the live view sends at most ``--rate`` messages a second. Messages are
written in log-time order (each topic read by its own reader and merged), the bag read once per
topic, in memory one message at a time.
"""

from __future__ import annotations

import heapq
import json
import os
from bisect import bisect_right
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from soul_ao.errors import BagError, ParameterError, ShapeError

EVENT_TOPICS = ("loop_events", "loop_diagnostics")
#: The MCAP metadata record saying what the file was made from.
METADATA_NAME = "soul_ao.bag_view"


@dataclass
class ViewExport:
    """What :func:`export_view` wrote: the file, its messages per channel, the frames of each array topic."""

    path: Path
    messages: dict[str, int] = field(default_factory=dict)
    frames: dict[str, tuple[int, int]] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)     #: topic -> why it is not shown
    frame_rate_hz: float = 0.0
    rate_hz: float | None = None
    force_limit_n: float = 0.0
    config_source: str = ""

    @property
    def message_count(self) -> int:
        return sum(self.messages.values())

    def describe(self) -> list[str]:
        lines = [f"wrote {self.path}: {self.message_count} messages on {len(self.messages)} channels "
                 f"({'every frame' if self.rate_hz is None else f'at most {self.rate_hz:g} frames/s of loop time'}, "
                 f"loop {self.frame_rate_hz:g} Hz, force histogram over +-{self.force_limit_n:g} N; "
                 f"configuration {self.config_source})"]
        width = max((len(t) for t in self.messages), default=0)
        for topic, n in sorted(self.messages.items()):
            span = self.frames.get(topic)
            lines.append(f"  {topic.ljust(width)}  {n:7d}" + (f"  frames {span[0]}..{span[1]}" if span else ""))
        for topic, why in sorted(self.skipped.items()):
            lines.append(f"  not shown: {topic}: {why}")
        return lines


def default_output(bag: str | os.PathLike[str]) -> Path:
    """``<bag>_view.mcap`` beside the bag directory (or beside an MCAP file, its stem + ``_view.mcap``)."""
    path = Path(bag).resolve()
    stem = path.stem if path.suffix == ".mcap" else path.name
    return path.with_name(f"{stem}_view.mcap")


def recorded_configuration(timeline: Sequence[Any], bag: str | os.PathLike[str] | None = None,
                           config_path: str | None = None, overrides: Sequence[str] = ()) -> tuple[Any, str]:
    """The run's configuration, and whence: the bag's run record with ``config_path``/``overrides``
    (``--config``/``--set``) over it; for an older bag, the controller's recorded ``config_file`` and
    ``overrides`` (or ``--config``/``--set`` when given)."""
    from soul_ao.bag.run_info import analysis_config, read_run
    from soul_ao.config import load_config

    if bag is not None and (read_run(bag) is not None or config_path or overrides):
        ac = analysis_config(bag, config_path, overrides)
        return ac.config, ac.note
    recorded = {c.name: c.value for c in timeline if c.source == "parameter_events:new"
                and c.node.rstrip("/").endswith("controller") and c.name in ("config_file", "overrides")}
    if not recorded:
        return load_config(), "built-in (the bag records none)"
    overrides = [str(x) for x in recorded.get("overrides") or [] if x]
    config_file = str(recorded.get("config_file") or "")
    return (load_config(config_file or None, overrides),
            f"the run's (config_file {config_file or 'built-in'}, overrides {' '.join(overrides) or 'none'})")


class _ForceLimit:
    """The ASM's force limit in effect at a log time: its recorded declarations and changes, else ``default``."""

    def __init__(self, timeline: Sequence[Any], default: float) -> None:
        changes = [(c.time_ns, float(c.value)) for c in timeline if c.name == "force_limit_n"
                   and c.node.rstrip("/").endswith("asm") and isinstance(c.value, (int, float))]
        self.times = [t for t, _ in changes]
        self.values = [v for _, v in changes]
        self.default = float(default)

    def at(self, time_ns: int) -> float:
        i = bisect_right(self.times, time_ns)
        return self.values[i - 1] if i else (self.values[0] if self.values else self.default)


class _Channels:
    """The output's schemas and channels, each registered at its first message."""

    def __init__(self, out: Any) -> None:
        self.out = out
        self.schemas: dict[str, int] = {}
        self.ids: dict[str, int] = {}

    def id(self, topic: str, kind: str) -> int:
        if topic not in self.ids:
            from soul_ao.live_messages import channel_schema

            name, encoding, data, message_encoding = channel_schema(kind)
            if kind not in self.schemas:
                self.schemas[kind] = self.out.register_schema(name, encoding, data)
            self.ids[topic] = self.out.register_channel(topic, message_encoding, self.schemas[kind], {})
        return self.ids[topic]


def _frame_times(first: int, n: int, log_ns: int, previous: tuple[int, int] | None, period_ns: float) -> np.ndarray:
    """Log times of frames ``first .. first+n-1`` of a message logged at ``log_ns`` (its last frame's time)."""
    back = np.arange(n - 1, -1, -1, dtype=np.float64)          # frames before the last one
    last = first + n - 1
    if previous is not None and last > previous[0]:
        per_frame = (log_ns - previous[1]) / (last - previous[0])
    else:
        per_frame = period_ns
    # offsets from the message's own log time: ns since the epoch do not fit a float64's 53 bits
    return log_ns - np.rint(back * per_frame).astype(np.int64)


def _array_messages(bag: Path, topic: str, order: int, *, period_ns: float, frames_per_message: float,
                    start_ns: int, limit: _ForceLimit, bins: int, export: ViewExport) -> Iterator[tuple]:
    """(log time, order, seq, channel topic, kind, bytes) of one array topic's frames and their images/histograms."""
    from soul_ao.bag.reader import iter_raw
    from soul_ao.frame_messages import decode_frames
    from soul_ao.live_messages import (FORCES_TOPIC, HISTOGRAM_SUFFIX, IMAGE_SUFFIX, frame_cdr, histogram_message,
                                       raw_image)

    previous: tuple[int, int] | None = None
    kept: int | None = None
    last_ns = start_ns
    seq = 0
    is_forces = topic.rsplit("/", 1)[-1] == FORCES_TOPIC
    for _, log_ns, raw in iter_raw(bag, [topic]):
        try:
            first, values, labels = decode_frames(raw, topic=topic)
        except ShapeError as err:
            raise BagError(f"bag {bag}: {err}") from err
        n = len(values)
        times = _frame_times(first, n, int(log_ns), previous, period_ns)
        previous = (first + n - 1, int(log_ns))
        for i in range(n):
            frame = first + i
            if kept is not None and kept <= frame < kept + frames_per_message * (1 - 1e-9):
                continue                                   # decimated (a frame going back restarts the count)
            kept = frame
            t = last_ns = max(int(times[i]), last_ns)      # never before this topic's previous message
            one = bytes(raw) if n == 1 else frame_cdr(frame, values[i], labels)
            span = export.frames.get(topic)
            export.frames[topic] = (frame, frame) if span is None else (min(span[0], frame), max(span[1], frame))
            yield t, order, seq, topic, "array", one
            if values.ndim == 3:
                yield t, order, seq + 1, topic + IMAGE_SUFFIX, "image", raw_image(values[i], frame, t, topic=topic).encode()
            if is_forces:
                histogram = histogram_message(values[i], frame, limit.at(int(log_ns)), bins)
                yield t, order, seq + 2, topic + HISTOGRAM_SUFFIX, "histogram", json.dumps(histogram).encode()
            seq += 3


def _json_messages(bag: Path, topic: str, order: int, export: ViewExport) -> Iterator[tuple]:
    """(log time, order, seq, topic, 'json', bytes) of every message of a loop_events/loop_diagnostics topic."""
    from soul_ao.bag.reader import iter_raw
    from soul_ao.live_messages import cdr_string

    for seq, (_, log_ns, raw) in enumerate(iter_raw(bag, [topic])):
        try:
            data = json.dumps(json.loads(cdr_string(raw, topic=topic))).encode()
        except (ShapeError, ValueError) as err:
            export.skipped[f"{topic} message {seq}"] = str(err)
            continue
        yield int(log_ns), order, seq, topic, "json", data


def export_view(bag: str | os.PathLike[str], output: str | os.PathLike[str] | None = None, *,
                rate_hz: float | None = None, namespace: str = "/soul", topics: Sequence[str] | None = None,
                histogram_bins: int | None = None, config_path: str | None = None,
                overrides: Sequence[str] = ()) -> ViewExport:
    """Write the live view's channels of bag ``bag`` into the MCAP file ``output`` (see the module docstring).

    The file is written beside as ``<output>.partial`` and renamed at the end, so a failure leaves no
    half-written output.

    Raises:
        BagError: the bag is missing, unreadable or damaged, holds none of the topics, or the output
            cannot be written (inside the bag, or not writable).
        ParameterError: ``rate_hz`` not finite and > 0, or fewer than 2 histogram bins.
    """
    from soul_ao.bag.events import read_parameter_timeline
    from soul_ao.bag.reader import open_bag
    from soul_ao.bag.schemas import FLOAT32_MULTI_ARRAY
    from soul_ao.bag.writer import McapOut
    from soul_ao.live_messages import DEFAULT_HISTOGRAM_BINS, DEFAULT_TOPICS

    bag = Path(bag)
    out_path = Path(output) if output is not None else default_output(bag)
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ParameterError(f"bag view: --rate must be a frame rate > 0 Hz, got {rate_hz}")
    bins = DEFAULT_HISTOGRAM_BINS if histogram_bins is None else int(histogram_bins)
    if bins < 2:
        raise ParameterError(f"bag view: --histogram-bins must be >= 2, got {bins}")
    info = open_bag(bag)
    if bag.is_dir() and out_path.resolve().parent == bag.resolve():
        raise BagError(f"bag view: the output {out_path} would be inside bag {bag}: write it elsewhere (-o)")
    timeline = read_parameter_timeline(bag)
    config, source = recorded_configuration(timeline, bag, config_path, overrides)
    export = ViewExport(path=out_path, frame_rate_hz=float(config.loop.frame_rate_hz), rate_hz=rate_hz,
                        force_limit_n=float(config.asm.force_limit_n), config_source=source)
    limit = _ForceLimit(timeline, config.asm.force_limit_n)
    if limit.values:
        export.force_limit_n = limit.values[-1]
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    period_ns = 1e9 / export.frame_rate_hz
    frames_per_message = 1.0 if rate_hz is None else max(export.frame_rate_hz / rate_hz, 1.0)
    streams = []
    for order, name in enumerate(list(topics or DEFAULT_TOPICS)):
        topic = f"{ns}/{name.strip('/')}"
        t = info.topics.get(topic)
        if t is None:
            continue
        if t.type_name != FLOAT32_MULTI_ARRAY:
            export.skipped[topic] = f"type {t.type_name}, expected {FLOAT32_MULTI_ARRAY}"
            continue
        streams.append(_array_messages(bag, topic, order, period_ns=period_ns, frames_per_message=frames_per_message,
                                       start_ns=info.start_time_ns, limit=limit, bins=bins, export=export))
    if not streams:
        raise BagError(f"bag {bag} holds none of the live view's topics under {ns or '/'} "
                       f"({', '.join(topics or DEFAULT_TOPICS)}); its topics: {', '.join(sorted(info.topics))}")
    for order, name in enumerate(EVENT_TOPICS, start=len(streams) + 1000):
        topic = f"{ns}/{name}"
        if topic in info.topics:
            streams.append(_json_messages(bag, topic, order, export))
    partial = out_path.with_name(out_path.name + ".partial")
    try:
        with open(partial, "wb") as stream:
            out = McapOut(stream, compression="zstd", profile="", library="soul_ao bag view")
            channels = _Channels(out)
            for log_ns, _, _, topic, kind, data in heapq.merge(*streams):
                sequence = export.messages[topic] = export.messages.get(topic, 0) + 1
                out.add_message(channels.id(topic, kind), log_ns, data, log_ns, sequence)
            # what the file was made from (also: a metadata index group that is not empty, as doctor asks)
            out.finish([(METADATA_NAME, {"bag": str(bag.resolve()), "frame_rate_hz": f"{export.frame_rate_hz:g}",
                                         "rate_hz": "every frame" if rate_hz is None else f"{rate_hz:g}",
                                         "force_limit_n": f"{export.force_limit_n:g}",
                                         "histogram_bins": str(bins), "configuration": source})])
        os.replace(partial, out_path)
    except OSError as err:
        raise BagError(f"bag view: cannot write {out_path}: {err.strerror or err}") from err
    finally:
        if partial.exists():
            partial.unlink()
    return export
