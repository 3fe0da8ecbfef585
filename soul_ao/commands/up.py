"""``soul-ao up``: the whole loop as four node processes, its state printed while it runs.

Builds (or loads) the calibration first so the nodes start fast (saying which: the cache used, or the
progress of a first calibration), starts ``turbulence_source``, ``wfs_camera``, ``controller`` and
``asm`` (and the recorder with ``--record``), and prints:

- a header with the run's configuration (profile, rate, WFS model, band, seeing, magnitude);
- one status line a second: frame, frame rate, residual, SR, the missed and late frame counts;
- each ``loop_events`` entry as it comes (which node, at which frame, what changed);
- a warning in plain words when real time is not held (missed + late frames above 0.1 % over the
  last 5 s), with the rate reached against the rate asked and what to do;
- an end-of-run summary, after ``--frames N`` as after Ctrl-C/SIGINT or SIGTERM, with the recorder's
  report when recording.

It stops every node cleanly (or after ``--frames N``). A node that dies is named, and the others are
stopped: nothing is left running; with ``--respawn`` it is started again instead, and a recorder
that dies (a full disk) is named while the loop goes on; a node that stops reporting is named
(:mod:`soul_ao.commands.up_faults`). While it runs, ``soul-ao param`` calls go through its gateway
(a client the nodes have discovered already: ~0.1 s a call instead of 0.1-3 s).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections import deque
from contextlib import contextmanager
from typing import Any, Iterator, Mapping, Sequence, TextIO

import numpy as np

from soul_ao.commands.common import add_config_arguments, config_from_args
from soul_ao.commands.up_recording import add_recording_arguments, bag_line, recording_parameters, recording_plan, \
    recording_size
from soul_ao.commands.up_faults import FaultHandler
from soul_ao.nodes import exit_codes, scheduling
from soul_ao.nodes.pacing import DEFAULT_PACING, PACING_MODES

HELP = "run the loop as ROS 2 nodes (one process each, or composed) and show its state; Ctrl-C stops all"

COUNTERS_HELP = """\
counters in the status line and the warnings (summed over the nodes):
  missed  frames that never ran before their deadline (real time: a turbulence tick more than a
          period late, or a frame a node skipped because its input came too late)
  late    frames where the WFS measured against a mirror shape older than due (the ASM's
          positions of frame k - delay had not arrived yet)
real time is "not held" when a node's missed + late exceed 0.1 % of the frames due (and 1 frame) over
the last 5 s, or the slowest node runs below 95 % of the rate asked (--pacing paced or realtime): lower
loop.frame_rate_hz (--set loop.frame_rate_hz=...), give the loop the machine (--rt-priority), or use
--pacing paced (deterministic: it slows down, the physics never changes).
  behind  (paced) frames released more than a frame period after their time: the loop ran slower
          than asked, with the same frames
pacing (default paced):
  lockstep  every node waits for its inputs, as fast as the machine allows; bit-identical to `soul-ao sim`
  paced     lock-step, frame k released no earlier than k periods after the first: the loop at its rate
            whenever the machine can, the same bits always
  realtime  a timer at the rate, as SOUL's RTC: what comes too late is missed; runs SCHED_FIFO
            (--rt-priority 20) by default
"""

#: SCHED_FIFO priority of the loop under --pacing realtime when --rt-priority is not given (the
#: physics depends on every deadline: a real RTC's loop threads run real-time). Lock-step pacings
#: default to normal scheduling: their physics never depends on the machine, and at real-time
#: priority a lock-step loop running flat out would leave the machine only the kernel's 5 %.
REALTIME_DEFAULT_PRIORITY = 20

#: --compose: how the loop nodes share processes (ROS 2 composition, see soul_ao.nodes.composed).
COMPOSITIONS: dict[str, Any] = {"none": False, "two": [("turbulence_source", "wfs_camera"), ("controller", "asm")],
                                "one": True}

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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = COUNTERS_HELP
    add_config_arguments(parser)
    parser.add_argument("--frames", type=int, default=0, help="stop after N frames (default: run until Ctrl-C)")
    parser.add_argument("--pacing", choices=PACING_MODES, default=DEFAULT_PACING,
                        help="paced (default: lock-step at the rate, deterministic), lockstep (as fast as it can) "
                             "or realtime (timer at loop.frame_rate_hz; late frames are missed)")
    parser.add_argument("--rt-priority", type=int, default=None, metavar="P",
                        help="SCHED_FIFO priority 1-99 of the loop nodes (recorder 5 below, live view normal); "
                             f"0: normal scheduling (default: {REALTIME_DEFAULT_PRIORITY} with --pacing realtime, else 0)")
    parser.add_argument("--cpu", action="append", default=[], metavar="PROCESS=CPUS",
                        help="pin a process (a loop node, a composed group's node, recorder) to CPUs, e.g. "
                             "--cpu controller=1 --cpu wfs_camera=0 (repeatable)")
    parser.add_argument("--namespace", default="/soul", help="ROS namespace (default /soul)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's)")
    parser.add_argument("--record", action="store_true", help="also start the recorder node")
    add_recording_arguments(parser)
    parser.add_argument("--period", type=float, default=1.0, help="seconds between status lines (default 1)")
    parser.add_argument("--view", action="store_true",
                        help="also start the live view: the loop in Foxglove at ws://HOST:PORT, parameters settable there")
    parser.add_argument("--view-port", type=int, default=None, help="live view port (default 8765; 0: any free port)")
    parser.add_argument("--view-host", default=None,
                        help="live view address (default 127.0.0.1; 0.0.0.0 to be seen from other machines)")
    parser.add_argument("--view-rate", type=float, default=None,
                        help="live view messages per topic per second (default 15)")
    parser.add_argument("--without", choices=("turbulence_source", "wfs_camera", "controller", "asm"),
                        help="leave this loop node out, for your own node to take its place: up prints the "
                             "command line (namespace, parameter file) to start it with")
    parser.add_argument("--respawn", action="store_true",
                        help="start a loop node that dies again (at most 5 times); it rejoins the loop, the "
                             "restart is printed and recorded (loop_events)")
    parser.add_argument("--compose", choices=tuple(COMPOSITIONS), default="none",
                        help="loop nodes per process: none (one process each, default), two (turbulence + WFS, "
                             "controller + ASM: fastest real time on two cores), one (all four); with --record the "
                             "recorder joins the turbulence source's process")


class _Stop(Exception):
    pass


# --- what is printed ---------------------------------------------------------------------------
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


# --- the command ---------------------------------------------------------------------------------
def main(args: argparse.Namespace) -> int:
    from soul_ao.nodes.graph import LOOP_NODES, LoopGraph, LoopMonitor
    from soul_ao.system import SoulSystem

    if args.frames < 0:
        print("soul-ao up: error: --frames must be >= 0", file=sys.stderr)
        return 2
    if args.rt_priority is None:
        args.rt_priority = REALTIME_DEFAULT_PRIORITY if args.pacing == "realtime" else scheduling.NORMAL
    groups = COMPOSITIONS[args.compose]
    groups = [LOOP_NODES] if groups is True else list(groups or [])
    processes = [*LOOP_NODES, *("+".join(g) for g in groups), *(["recorder"] if args.record else [])]
    try:
        scheduling.check_priority(args.rt_priority)
        affinity = scheduling.parse_affinity(args.cpu, processes)
    except scheduling.SchedulingError as err:
        print(f"soul-ao up: error: {err}", file=sys.stderr)
        return 2
    if args.without and args.compose != "none":
        print("soul-ao up: error: --without needs one process per node (--compose none)", file=sys.stderr)
        return 2
    if args.view:
        from soul_ao.errors import ParameterError
        from soul_ao.nodes.live_view import LiveViewOptions

        try:
            options = LiveViewOptions(**view_parameters(args))
            options.check()
            port_free(options.host, options.port)
        except ParameterError as err:
            print(f"soul-ao up: error: --view: {err}", file=sys.stderr)
            return 2
    try:
        recording = recording_plan(args)
    except ValueError as err:
        print(f"soul-ao up: error: {err}", file=sys.stderr)
        return 2
    config = config_from_args(args)
    print(header(config, args), flush=True)
    if (refusal := scheduling.realtime_refusal(args.rt_priority)) is not None:
        print(f"soul-ao up: {refusal}", file=sys.stderr, flush=True)
    with calibration_report():
        system = SoulSystem.build(config)
    node_parameters: dict[str, dict[str, Any]] = {}
    if recording is not None:
        node_parameters = recording_parameters(recording, args.namespace)
        print(f"recording to {recording['output']}: {recording_size(system, recording, args.namespace)}", flush=True)

    stop_signal: list[str] = []

    def on_signal(signum: int, frame: object) -> None:
        if stop_signal:                          # a second signal while stopping: let the stop finish
            return
        stop_signal.append(signal.Signals(signum).name)
        raise _Stop(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    graph = LoopGraph(args.config, args.overrides, namespace=args.namespace, pacing=args.pacing,
                      rt_priority=args.rt_priority, cpus=affinity,
                      recorder_composed=args.compose != "none",
                      domain_id=args.domain_id, with_recorder=args.record, max_frames=args.frames,
                      composed=COMPOSITIONS[args.compose], node_parameters=node_parameters)
    if args.without:
        graph.nodes = [n for n in graph.nodes if n.name != args.without]
    if args.view:
        graph.add_node("live_view", parameters=view_parameters(args))
    monitor = gateway = faults = None
    status = 0
    started = time.monotonic()
    how = "stopped"
    last_values: tuple[float, float] | None = None
    last_frame_seen: int | None = None
    rate = config.loop.frame_rate_hz
    watch = RealTimeWatch(rate, check_rate=args.pacing != "lockstep", pacing=args.pacing)
    try:
        graph.start()
        print(f"started {', '.join(f'{n.name} (pid {n.pid})' for n in graph.nodes)}; "
              f"{args.pacing}, namespace {args.namespace}", file=sys.stderr)
        if args.without:
            print(f"left out: {args.without}; the loop waits for your node in its place (docs/interface.md), "
                  f"started e.g. as: python -m YOUR_MODULE --ros-args -r __ns:={graph.namespace} "
                  f"--params-file {graph.parameters_file}", flush=True)
        monitor = LoopMonitor(["strehl"], namespace=args.namespace, domain_id=args.domain_id, keep_values=False)
        faults = FaultHandler(graph, monitor, respawn=args.respawn)
        gateway = _start_gateway(args, [name for n in graph.nodes if n.name != "live_view"
                                        for name in (n.hosted or (n.name,))] + ([args.without] if args.without else []))
        view_said = not args.view
        waiting = WaitingLine()
        printed = 0
        last_frame, last_t = None, time.monotonic()
        next_status = time.monotonic() + args.period
        while True:
            time.sleep(min(0.1, args.period))
            with monitor._lock:
                new_events = monitor.events[printed:]
            printed += len(new_events)
            if new_events:
                waiting.interrupt()
            for event in new_events:
                print(format_event(event), flush=True)
            if not view_said and (line := view_address(graph.log("live_view"))):
                view_said = True
                waiting.interrupt()
                print(f"live view: {line} (Foxglove: Open connection > Foxglove WebSocket; layout "
                      "config/foxglove_layout.json)", flush=True)
            dead = [(n, rc) for n, rc in graph.poll()]
            finished = finished_loop_nodes(graph, dead)
            if args.frames and finished >= set(LOOP_NODES) - {args.without}:   # the recorder is stopped below
                how = "done"
                break
            failed = [(n, rc) for n, rc in dead if (rc not in exit_codes.FINISHED_CODES or not args.frames)
                      and n not in faults.lost]
            for name, rc in list(failed):            # respawned, or not vital (up_faults): the run goes on
                if (line := faults.survive(name, rc, "\n".join(graph.log(name).splitlines()[-5:]))) is not None:
                    print(line, file=sys.stderr, flush=True)
                    failed.remove((name, rc))
            if failed:
                for name, rc in failed:
                    print(f"soul-ao up: node {name} DIED (exit code {rc}); last log lines:\n"
                          + "\n".join(graph.log(name).splitlines()[-5:]), file=sys.stderr)
                status = 1
                how = "stopped (a node died)"
                break
            now = time.monotonic()
            if now < next_status:
                continue
            next_status = now + args.period
            if "strehl" in monitor.last:
                if waiting.shown:
                    waiting.end()
                with monitor._lock:       # (the messages themselves: SilenceWatch tells a new one by identity)
                    reports = dict(monitor.diagnostics)
                for line in faults.silence.update(reports, now):
                    print(line, file=sys.stderr, flush=True)
                frame, values = monitor.last["strehl"]
                last_values, last_frame_seen = (float(values[0]), float(values[1])), frame
                shown_rate = 0.0 if last_frame is None else (frame - last_frame) / (now - last_t)
                last_frame, last_t = frame, now
                with monitor._lock:
                    diag = {n: dict(d) for n, d in monitor.diagnostics.items()}
                missed = sum(int(d.get("missed") or 0) for d in diag.values())
                late = sum(int(d.get("late") or 0) for d in diag.values())
                print(f"frame {frame:7d}  {shown_rate:7.0f} frames/s (x{shown_rate / rate:.2f} real time)"
                      f"  residual {values[1]:7.1f} nm  SR({config.science.band}) {values[0]:.3f}"
                      f"  missed {missed} late {late}", flush=True)
                note = watch.update(diag, now)
                if note:
                    print(note, flush=True)
            else:
                waiting.tick()
    except _Stop as stop:
        how = f"stopped by {stop}"
        print(f"soul-ao up: {stop}: stopping the nodes", file=sys.stderr)
    finally:
        elapsed = time.monotonic() - started
        # The nodes first, the monitor still listening: a node stopped by a signal publishes the frames
        # of its last telemetry batch as it stops, and the loop ran on while up was being stopped.
        codes = graph.stop()
        diag_final: dict[str, dict[str, Any]] = {}
        events: list[dict[str, Any]] = []
        if monitor is not None:
            if (last := settled_last(monitor, "strehl")) is not None:
                frame, values = last
                last_values, last_frame_seen = (float(values[0]), float(values[1])), frame
            with monitor._lock:
                diag_final = {n: dict(d) for n, d in monitor.diagnostics.items()}
                events = list(monitor.events)
        if gateway is not None:
            gateway.close()
        if monitor is not None:
            monitor.close()
        frames = args.frames if how == "done" else (None if last_frame_seen is None else last_frame_seen + 1)
        print("\n".join(summary_lines(how=how, frames=frames, seconds=elapsed, rate_asked_hz=rate,
                                      pacing=args.pacing, last=last_values, band=config.science.band,
                                      diagnostics=diag_final, events=events)), flush=True)
        if args.record:
            report = graph.log("recorder").splitlines()
            start = next((i for i, line in enumerate(report) if "recorded" in line and "published" in line), None)
            if start is not None:
                print("recorder:\n" + "\n".join(report[start:]), flush=True)
            else:
                print("recorder: no report in its log (last lines below)\n"
                      + "\n".join(report[-5:]), flush=True)
            if recording is not None:
                print(bag_line(recording["output"]), flush=True)
        graph.close()
        for s, handler in old.items():
            signal.signal(s, handler)
        for name, rc in codes.items():
            if rc == exit_codes.TEARDOWN_CUT:
                print(f"soul-ao up: warning: node {name} {exit_codes.describe(rc)}", file=sys.stderr)
        if faults is not None and (died := [n for n, rc in faults.lost.items() if rc]):
            print(f"soul-ao up: the run went on without {', '.join(died)}, which died: exit code 1", file=sys.stderr)
            status = 1
        left = [n for n, rc in codes.items() if rc is None]
        if left:
            print(f"soul-ao up: could not stop {', '.join(left)}", file=sys.stderr)
            status = 1
    return status


def settled_last(monitor: Any, topic: str, quiet_s: float = 0.3, timeout_s: float = 3.0) -> tuple[int, Any] | None:
    """The last frame of ``topic`` once the monitor has taken what is in its queue (nothing new for
    ``quiet_s``, at most ``timeout_s``): after the nodes stopped, their last telemetry batch."""
    deadline = time.monotonic() + timeout_s
    last, since = monitor.last.get(topic), time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - since < quiet_s:
        time.sleep(0.05)
        if (now := monitor.last.get(topic)) is not last:
            last, since = now, time.monotonic()
    return last


def finished_loop_nodes(graph: Any, dead: Sequence[tuple[str, int]]) -> set[str]:
    """The loop nodes whose process has exited having finished its run: a composed process
    (``turbulence_source+wfs_camera``) stands for each node it hosts."""
    return {name for process, rc in dead if rc in exit_codes.FINISHED_CODES
            for name in (graph.node(process).hosted or (process,))}


def view_parameters(args: argparse.Namespace) -> dict[str, Any]:
    """The live view's ROS parameters from ``--view-port``, ``--view-host``, ``--view-rate`` (those given)."""
    given = {"port": args.view_port, "host": args.view_host, "rate_hz": args.view_rate}
    return {k: v for k, v in given.items() if v is not None}


def port_free(host: str, port: int) -> None:
    """ParameterError when ``host:port`` cannot be listened on (taken, or not an address of this machine)."""
    import socket

    from soul_ao.errors import ParameterError

    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        try:
            probe.bind((host, port))
        except OSError as err:
            raise ParameterError(f"cannot listen on {host}:{port} ({err.strerror}): another live view? "
                                 "--view-port P, or 0 for any free port") from err


def view_address(log: str) -> str | None:
    """``ws://host:port`` from the live view's log once it serves, else None."""
    import re

    match = re.search(r"serving (ws://\S+)", log)
    return match.group(1) if match else None


def _start_gateway(args: argparse.Namespace, nodes: Sequence[str]) -> Any:
    """The parameter gateway for ``soul-ao param`` (None, with a note, where it cannot start)."""
    from soul_ao.commands.param import run_request
    from soul_ao.nodes.param_gateway import ParamGateway

    try:
        return ParamGateway(run_request, namespace=args.namespace, domain_id=args.domain_id, nodes=nodes)
    except OSError as err:
        print(f"soul-ao up: no parameter gateway ({err}); soul-ao param will talk to the nodes directly",
              file=sys.stderr)
        return None

