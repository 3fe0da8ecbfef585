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
(:mod:`soul_ao.commands.up_faults`); what it prints is :mod:`soul_ao.commands.up_output`. While it
runs, ``soul-ao param`` calls go through its gateway (a client the nodes have discovered already:
~0.1 s a call instead of 0.1-3 s).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from typing import Any, Sequence

from soul_ao.commands.common import add_config_arguments, config_from_args
from soul_ao.commands.up_recording import add_recording_arguments, bag_line, recording_parameters, recording_plan, \
    recording_size
from soul_ao.commands.up_faults import FaultHandler
from soul_ao.commands.up_graph import COMPOSITIONS, REALTIME_DEFAULT_PRIORITY, loop_graph, rt_priority
from soul_ao.commands.up_output import RealTimeWatch, WaitingLine, calibration_report, format_event, header, \
    summary_lines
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


def main(args: argparse.Namespace) -> int:
    from soul_ao.nodes.graph import LOOP_NODES, LoopMonitor
    from soul_ao.system import SoulSystem

    if args.frames < 0:
        print("soul-ao up: error: --frames must be >= 0", file=sys.stderr)
        return 2
    args.rt_priority = rt_priority(args)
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
    graph = loop_graph(args, affinity, node_parameters)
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
              f"{args.pacing}, namespace {args.namespace}; node logs (until up ends) in {graph.log_dir}", file=sys.stderr)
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

