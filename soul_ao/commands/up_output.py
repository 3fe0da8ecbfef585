"""What ``soul-ao up`` prints while the loop runs: the header, the events, the real-time watch, the summary.

- :func:`header`: the run's configuration in one line;
- :func:`format_event`: one ``loop_events`` entry in words (which node, at which frame, what changed);
- :class:`RealTimeWatch`: the status line a second and, in plain words, when real time is not held;
- :class:`WaitingLine` and :func:`calibration_report`: what the wait for the nodes and a first
  calibration look like;
- :func:`summary_lines`: the end-of-run summary.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from contextlib import contextmanager
from typing import Any, Iterator, Mapping, Sequence, TextIO

import numpy as np

#: Real time not held: (missed + late) above this fraction of the frames over the window.
OVERLOAD_FRACTION = 1e-3
#: Seconds of diagnostics the real-time judgement looks back over.
OVERLOAD_WINDOW_S = 5.0
#: Real time not held either (real-time pacing) when the slowest node runs below this fraction of the rate asked.
RATE_HELD_FRACTION = 0.95
#: ... and at least this many of them (one hiccup in a window is not an overload).
OVERLOAD_MIN_COUNT = 2
#: Seconds between two repeats of the same overload warning.
OVERLOAD_REPEAT_S = 10.0


def header(config: Any, args: argparse.Namespace) -> str:
    """The run's configuration in one line."""
    c = config
    return (f"soul-ao up: profile {c.controller.profile} (gain {c.controller.gain:g}, {c.controller.n_controlled} "
            f"modes controlled of {c.modes.n_modes}), {c.loop.frame_rate_hz:g} Hz, delay {c.loop.delay_frames} "
            f"frames, WFS {c.wfs.model} {c.wfs.n_subapertures}x{c.wfs.n_subapertures}, band {c.science.band}, "
            f"seeing {c.atmosphere.seeing_arcsec:g}\", R = {c.guide_star.magnitude_r:g} mag; "
            f"pacing {args.pacing}, namespace {args.namespace}"
            + (f", SCHED_FIFO {args.rt_priority}" if getattr(args, "rt_priority", 0) else "")
            + ("" if args.domain_id is None else f", ROS domain {args.domain_id}")
            + (", recording" if args.record else "")
            + (", live view" if getattr(args, "view", False) else ""))


def _short(value: Any, max_items: int = 6) -> str:
    """A value for one line: long lists as their length and range."""
    if isinstance(value, (list, tuple)):
        if len(value) > max_items:
            numbers = [v for v in value if isinstance(v, (int, float)) and not isinstance(v, bool)]
            if len(numbers) == len(value):
                lo, hi = min(numbers), max(numbers)
                return f"[{len(value)} values, {lo:g}]" if lo == hi else f"[{len(value)} values, {lo:g}..{hi:g}]"
            return f"[{len(value)} values]"
        return "[" + ", ".join(_short(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_short(v)}" for k, v in value.items()) + "}"
    return str(value)


#: Event names in words (others are printed as their name).
EVENT_WORDS = {
    "parameters": "parameters took effect",
    "parameter_error": "parameter change FAILED",
    "started": "started",
    "loop_opened": "LOOP OPENED",
    "loop_closed": "loop closed",
    "limits_exceeded": "ASM limits exceeded",
    "limits_ok": "ASM back within its limits",
}


def format_event(event: Mapping[str, Any]) -> str:
    """One ``loop_events`` entry as a line: ``frame 1234  /soul/controller: parameters took effect: gain_scale = 0.5``.

    Generic: any event prints its node, frame, name and every other field (``reason``, ``changes``...).
    """
    fields = {k: v for k, v in event.items() if k not in ("node", "event", "frame", "stamp_ns")}
    name = str(event.get("event", "?"))
    frame = event.get("frame")
    where = f"frame {frame:>7}" if isinstance(frame, int) else "frame       ?"
    text = f"{where}  {event.get('node', '?')}: {EVENT_WORDS.get(name, name.replace('_', ' '))}"
    changes = fields.pop("changes", None)
    parts = []
    if isinstance(changes, dict):
        parts.append(", ".join(f"{k} = {_short(v)}" for k, v in changes.items()))
    reason = fields.pop("reason", None)
    parts.extend(f"{k} = {_short(v)}" for k, v in fields.items())
    if reason is not None:
        parts.append(f"reason: {reason}")
    return text + (": " + "; ".join(parts) if parts else "")


class RealTimeWatch:
    """Whether real time is held, from the nodes' ``loop_diagnostics`` (fed in, one dict per node).

    Over the last ``window_s`` seconds: the loop's frames (the slowest node's), the missed and late
    frames (summed over nodes); real time is not held when missed + late exceed ``fraction`` of the
    frames (and are at least ``min_count``), or (``check_rate``: real-time pacing) the slowest node runs
    below 95 % of the rate asked. :meth:`update` returns a warning (or a recovery note) when there is something to say.
    """

    def __init__(self, rate_asked_hz: float, *, window_s: float = OVERLOAD_WINDOW_S,
                 fraction: float = OVERLOAD_FRACTION, repeat_s: float = OVERLOAD_REPEAT_S,
                 min_count: int = OVERLOAD_MIN_COUNT, check_rate: bool = True, pacing: str = "realtime") -> None:
        self.rate_asked_hz, self.window_s, self.fraction, self.repeat_s = rate_asked_hz, window_s, fraction, repeat_s
        self.min_count, self.check_rate, self.pacing = min_count, check_rate, pacing
        self.samples: deque[tuple[float, dict[str, dict[str, Any]]]] = deque()
        self.overloaded = False
        self._last_warning = -float("inf")
        #: missed + late + behind over all nodes when a note last said them, and when
        self._said_bad: int | None = None
        self._said_at = -float("inf")
        self._previous: dict[str, dict[str, Any]] | None = None

    def judge(self, now: float) -> dict[str, Any] | None:
        """Figures over the window, None if it is too short: frames due (the rate asked over the window,
        or more if a node did more), missed and late (summed over the nodes), the worst node's share of
        missed + late frames, and the rate reached (the frames the slowest node processed per second)."""
        if len(self.samples) < 2:
            return None
        t_new, new = self.samples[-1]
        t_old, old = next(((t, d) for t, d in self.samples if t_new - t <= self.window_s), self.samples[0])
        if t_new - t_old < min(1.0, self.window_s / 2):
            return None
        nodes = [n for n in new if n in old]
        if not nodes:
            return None

        def delta(key: str, node: str) -> int:
            return max(int(new[node].get(key) or 0) - int(old[node].get(key) or 0), 0)

        dt = t_new - t_old
        frames = {n: delta("frames", n) for n in nodes}
        bad = {n: delta("missed", n) + delta("late", n) + delta("behind", n) for n in nodes}
        slowest = min(frames, key=frames.get)
        worst = max(bad, key=bad.get)
        due = max(int(round(self.rate_asked_hz * dt)), max(frames.values()), 1)
        # The rate reached: the nodes' own figure (frames over their exact diagnostics period), the slowest
        # node's median over the window; else from the frame counters (which may be up to 1 s stale).
        reported = []
        for t, d in self.samples:
            rates = [float(x["rate_hz"]) for x in d.values() if x.get("rate_hz")]
            if t >= t_old and rates:
                reported.append(min(rates))
        rate = float(np.median(reported)) if len(reported) >= 2 else frames[slowest] / dt
        if reported:
            slowest = min((n for n in nodes if new[n].get("rate_hz")), key=lambda n: float(new[n]["rate_hz"]),
                          default=slowest)
        return {"seconds": dt, "frames": due, "missed": sum(delta("missed", n) for n in nodes),
                "late": sum(delta("late", n) for n in nodes), "behind": sum(delta("behind", n) for n in nodes),
                "rate_hz": rate, "slowest": slowest,
                "worst": worst, "worst_bad": bad[worst], "fraction": bad[worst] / due}

    def update(self, diagnostics: Mapping[str, Mapping[str, Any]], now: float) -> str | None:
        # A node's first diagnostics after its start mix the start-up with the loop: a sample counts
        # only when every node had frames done in the previous one too.
        previous, self._previous = self._previous, {n: dict(d) for n, d in diagnostics.items()}
        if previous is None or not all(int((previous.get(n) or {}).get("frames") or 0) > 0 for n in diagnostics):
            return None
        self.samples.append((now, {n: dict(d) for n, d in diagnostics.items()}))
        while len(self.samples) > 2 and now - self.samples[1][0] >= self.window_s:
            self.samples.popleft()
        j = self.judge(now)
        if j is None:
            return None
        slow = self.check_rate and j["rate_hz"] < RATE_HELD_FRACTION * self.rate_asked_hz
        # paced: a frame released late is a stall, not a change of the physics; the rate is what counts
        bad = slow if self.pacing == "paced" else \
            slow or j["worst_bad"] > max(self.fraction * j["frames"], self.min_count - 1)
        total = sum(int(d.get(k) or 0) for d in diagnostics.values() for k in ("missed", "late", "behind"))
        if self._said_bad is None:
            self._said_bad, self._said_at = total, now
        if bad and (not self.overloaded or now - self._last_warning >= self.repeat_s):
            self.overloaded, self._last_warning = True, now
            self._said_bad, self._said_at = total, now
            return self.warning(j)
        climbed, elapsed = total - self._said_bad, now - self._said_at
        if not bad and not self.overloaded and elapsed >= self.repeat_s \
                and climbed >= max(self.min_count, self.fraction * self.rate_asked_hz * elapsed):
            # no node's window was overloaded, but over all nodes the counters climb: say it (every repeat_s at most)
            note = (f"real time slipped: {climbed} frames missed, late or behind (all nodes) over the last "
                    f"{elapsed:.0f} s ({total} since the start), above {100 * self.fraction:g} % of the frames though "
                    f"no node lost that many in any {self.window_s:g} s")
            self._said_bad, self._said_at = total, now
            return note
        if not bad and self.overloaded:
            self.overloaded = False
            self._said_bad, self._said_at = total, now
            return (f"real time held again: {j['rate_hz']:.0f} frames/s of the {self.rate_asked_hz:g} asked, "
                    f"no missed or late frame over the last {j['seconds']:.0f} s")
        return None

    def warning(self, j: Mapping[str, Any]) -> str:
        suggestion = max(1, int(j["rate_hz"] * 0.8 // 10 * 10) or int(j["rate_hz"] * 0.8))
        if self.pacing == "paced":
            return (f"RATE NOT HELD: over the last {j['seconds']:.0f} s the loop ran {j['rate_hz']:.0f} frames/s of the "
                    f"{self.rate_asked_hz:g} asked (x{j['rate_hz'] / self.rate_asked_hz:.2f}; the slowest node, "
                    f"{j['slowest']}, processed that many); {j['behind']} frames were released more than a period "
                    f"after their time. Paced: the loop slows down, the frames are the same. This machine's lock-step "
                    f"capacity is below the rate: lower it (--set loop.frame_rate_hz={suggestion}), compose the "
                    f"loop (--compose two) or give it the machine (--rt-priority 20).")
        return (f"REAL TIME NOT HELD: over the last {j['seconds']:.0f} s the loop ran {j['rate_hz']:.0f} frames/s of "
                f"the {self.rate_asked_hz:g} asked (x{j['rate_hz'] / self.rate_asked_hz:.2f}; the slowest node, "
                f"{j['slowest']}, processed that many); {j['worst']} missed or was late on {j['worst_bad']} of the "
                f"{j['frames']} frames due ({100 * j['fraction']:.1f} %). Over all nodes: missed {j['missed']} = "
                f"frames that never ran before their deadline, late {j['late']} = the WFS measured against a mirror "
                f"shape older than due. The loop is not running as SOUL would at this rate. Lower the rate "
                f"(--set loop.frame_rate_hz={suggestion}), give the loop the machine (--rt-priority 20) or use "
                f"--pacing paced (deterministic: it slows down, the physics does not change).")


class WaitingLine:
    """``waiting for the first frame... 12 s`` as one line that updates (a terminal) or is said once."""

    def __init__(self, stream: TextIO = sys.stderr) -> None:
        self.stream, self.start, self.shown, self.said = stream, time.monotonic(), False, False
        self.tty = bool(getattr(stream, "isatty", lambda: False)())

    def interrupt(self) -> None:
        """Other lines come (events): end the updating line there; it goes on below them."""
        if self.tty and self.shown:
            self.stream.write("\n")
            self.stream.flush()
        self.shown = False

    def tick(self, what: str = "waiting for the first frame") -> None:
        if self.said and not self.tty:
            return
        self.said = True
        elapsed = time.monotonic() - self.start
        if self.tty:
            self.stream.write(f"\r{what}... {elapsed:4.0f} s")
            self.stream.flush()
        elif not self.shown:
            print(f"{what}...", file=self.stream, flush=True)
        self.shown = True

    def end(self) -> None:
        if self.tty and self.shown:
            self.stream.write(f"\rfirst frame after {time.monotonic() - self.start:.0f} s" + " " * 20 + "\n")
            self.stream.flush()
        self.shown = False
        self.tty = False


@contextmanager
def calibration_report(stream: TextIO = sys.stderr) -> Iterator[list[dict[str, Any]]]:
    """Say, while :meth:`SoulSystem.build` runs, whether the calibration cache is used and how far a first
    calibration has come (the interaction matrix's modes, with the time left).

    The physics has no progress callback: this wraps, for the duration, ``CalibrationCache.get_or_build``
    (to tell a cache hit from a build) and the ``interaction_matrix`` that :mod:`soul_ao.system` calls
    (to count its push-pull measurements). Yields the list of what happened (name, cached, path, seconds).
    """
    import soul_ao.system as system
    from soul_ao.physics.calibration import CalibrationCache

    done: list[dict[str, Any]] = []
    tty = bool(getattr(stream, "isatty", lambda: False)())
    original_get, original_interaction = CalibrationCache.get_or_build, system.interaction_matrix

    def get_or_build(self: Any, name: str, description: dict, build: Any, expected: dict) -> Any:
        t0 = time.perf_counter()
        built = []

        def counted_build() -> Any:
            built.append(True)
            print(f"calibration: {name} not in the cache {self.directory}: computing it "
                  "(once for this configuration)", file=stream, flush=True)
            return build()

        arrays = original_get(self, name, description, counted_build, expected)
        path = self.path(name, self.key(description))
        entry = {"name": name, "cached": not built, "path": str(path), "seconds": time.perf_counter() - t0}
        done.append(entry)
        if built:
            print(f"calibration: {name} computed in {entry['seconds']:.1f} s, saved to {path}", file=stream, flush=True)
        else:
            print(f"calibration: {name} loaded from the cache ({path})", file=stream, flush=True)
        return arrays

    def interaction_matrix(sense: Any, basis: Any, pupil: Any, amplitude_nm: float) -> Any:
        total, t0 = 2 * basis.n_modes, time.perf_counter()
        calls = [0, 0.0]

        def counted(opd: Any) -> Any:
            out = sense(opd)
            calls[0] += 1
            now = time.perf_counter()
            if calls[0] == total or now - calls[1] >= (0.2 if tty else 10.0):
                calls[1] = now
                modes, elapsed = calls[0] // 2, now - t0
                left = elapsed * (total - calls[0]) / calls[0]
                text = (f"calibration: interaction matrix, mode {modes}/{basis.n_modes} "
                        f"({100 * calls[0] / total:.0f} %), {elapsed:.0f} s, ~{left:.0f} s left")
                stream.write(("\r" + text) if tty else (text + "\n"))
                if tty and calls[0] == total:
                    stream.write("\n")
                stream.flush()
            return out

        return original_interaction(counted, basis, pupil, amplitude_nm)

    CalibrationCache.get_or_build = get_or_build
    system.interaction_matrix = interaction_matrix
    try:
        yield done
    finally:
        CalibrationCache.get_or_build = original_get
        system.interaction_matrix = original_interaction


def summary_lines(*, how: str, frames: int | None, seconds: float, rate_asked_hz: float, pacing: str,
                  last: tuple[float, float] | None, band: str, diagnostics: Mapping[str, Mapping[str, Any]],
                  events: Sequence[Mapping[str, Any]]) -> list[str]:
    """The end-of-run summary (after --frames as after a signal)."""
    lines = [f"{how}: {frames if frames is not None else 'no'} frames in {seconds:.1f} s since start"
             + (f" ({frames / seconds:.0f} frames/s, x{frames / seconds / rate_asked_hz:.2f} real time)"
                if frames and seconds > 0 else "")]
    if last is not None:
        lines.append(f"  last residual {last[1]:.1f} nm, SR({band}) {last[0]:.3f}")
    missed = sum(int(d.get("missed") or 0) for d in diagnostics.values())
    late = sum(int(d.get("late") or 0) for d in diagnostics.values())
    refused = sum(int(d.get("refused") or 0) for d in diagnostics.values())
    errors = sum(int(d.get("publish_errors") or 0) for d in diagnostics.values())
    behind = sum(int(d.get("behind") or 0) for d in diagnostics.values())
    lines.append(f"  missed {missed}, late {late}{f', behind {behind}' if pacing == 'paced' else ''} frames ({pacing}); "
                 f"refused messages {refused}, publish errors {errors}")
    counts: dict[str, int] = {}
    for e in events:
        counts[str(e.get("event"))] = counts.get(str(e.get("event")), 0) + 1
    if counts:
        lines.append("  events: " + ", ".join(f"{n} x{c}" for n, c in sorted(counts.items())))
    return lines
